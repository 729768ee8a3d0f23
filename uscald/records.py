"""Observation files: what a calibration measured, as JSON, validated by pydantic.

`uscald demo --save-observations FILE` writes one; `uscald solve FILE` identifies from
one. The format is a boundary: field engineers keep these files with the cell's records.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError

from uscald.config import ConfigError
from uscald.identification.observations import Observation

FORMAT = "uscald-observations/1"

Finite = Annotated[float, Field(allow_inf_nan=False)]


class ObservationRecord(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    joints_deg: Annotated[list[Finite], Field(min_length=6, max_length=6)]
    face: Annotated[StrictInt, Field(ge=0, le=2)]  # strict: no true, 1.0 or "0"
    water_path_mm: Annotated[float, Field(gt=0, allow_inf_nan=False)]


class ObservationFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    format: str = FORMAT
    cell: str
    observations: list[ObservationRecord]


def save_observations(path: Path, cell: str, observations: list[Observation]) -> None:
    doc = ObservationFile(
        cell=cell,
        observations=[
            ObservationRecord(
                joints_deg=[float(v) for v in o.joints_deg], face=o.face,
                water_path_mm=o.water_path_mm,
            )
            for o in observations
        ],
    )
    path.write_text(doc.model_dump_json(indent=1) + "\n")


def load_observations(path: Path) -> tuple[str, list[Observation]]:
    try:
        raw = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno}") from None
    try:
        doc = ObservationFile.model_validate(raw)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(x) for x in e["loc"])
        raise ConfigError(f"{path}: {loc}: {e['msg']} (value: {e.get('input')!r})") from None
    if doc.format != FORMAT:
        raise ConfigError(f"{path}: format {doc.format!r}: expected {FORMAT!r}")
    return doc.cell, [
        Observation(np.array(r.joints_deg), r.face, r.water_path_mm) for r in doc.observations
    ]
