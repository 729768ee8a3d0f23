"""What a calibration gives the cell's programs, over the REST API: compensated targets
(POST /api/v1/compensate) and the calibrated model exported (GET
/api/v1/calibrations/ID/export). The math is uscald.compensation and uscald.export; here
the run is found and the controller's correction read (the one the targets are for)."""

# No `from __future__ import annotations`: FastAPI reads the routes' annotations, which
# name the app's dependencies (local to create_app), at registration.
import asyncio
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from uscald.compensation import CalibratedCell, Target, compensate
from uscald.export import export
from uscald.service.models import CompensateOut, CompensateRequest
from uscald.service.runner import ConflictError, NotFoundError, Runner

MEDIA = {"urdf": "application/xml", "dh-csv": "text/csv", "toml": "application/toml"}
SUFFIX = {"urdf": "urdf", "dh-csv": "csv", "toml": "toml"}


async def calibrated_cell(runner: Runner,
                          run_id: str | None) -> tuple[str, CalibratedCell, int]:
    """The run (the last applied one when None) as a CalibratedCell, for the correction
    the controller holds now; its id and that correction's version. A run not succeeded
    (or none applied yet) is a ConflictError naming it."""
    if run_id is None:
        rows = await runner.store.list_runs(1000)
        row = next((r for r in rows if (r.get("applied") or {}).get("version") is not None),
                   None)
        if row is None:
            raise ConflictError("no calibration applied yet: apply a run first, or name "
                                "one (run_id)", state="not_calibrated")
    else:
        row = await runner.store.get_run(run_id)
        if row is None:
            raise NotFoundError(f"run {run_id}: no such run")
    if row["state"] != "succeeded" or not row.get("result"):
        raise ConflictError(f"run {row['id']} is {row['state']}: only a succeeded run has a "
                            "calibrated model", state=row["state"])
    held = await runner.read_correction()
    cell = CalibratedCell.of_run(runner.robot, row["result"], np.array(held.values_deg))
    return str(row["id"]), cell, held.version


def add_product_routes(api: APIRouter, who: Any, runner_dep: Any,
                       posting: dict[int | str, dict[str, Any]],
                       conflict: dict[int | str, dict[str, Any]]) -> None:
    """The two routes, on the API's router (its auth and runner dependencies, and the
    error responses a POST and a conflict document)."""

    @api.post("/compensate", response_model=CompensateOut, responses={**posting, **conflict})
    async def compensate_targets(body: CompensateRequest, request: Request, who_: who,
                                 runner: runner_dep) -> CompensateOut:
        """The joints to command (and the Cartesian targets for the controller's own
        kinematics) so that the arm reaches each target under the run's calibrated
        model, for the correction the controller holds; a target that cannot be has
        its error, named."""
        request.state.audit = {"run_id": body.run_id, "targets": len(body.targets)}
        run_id, cell, version = await calibrated_cell(runner, body.run_id)
        targets = [Target(t.name, None if t.pose is None else np.array(t.pose),
                          None if t.joints_deg is None else np.array(t.joints_deg),
                          None if t.seed_deg is None else np.array(t.seed_deg))
                   for t in body.targets]
        out = await asyncio.to_thread(
            compensate, cell, targets, None if body.tool is None else np.array(body.tool),
            np.array(runner.cell.verification_reference_deg))
        ok = sum(1 for c in out if c.ok)
        return CompensateOut(run_id=run_id, correction_version=version,
                             zero_deg=[float(v) for v in cell.zero_deg], reached=ok,
                             failed=len(out) - ok, results=[c.as_dict() for c in out])

    @api.get("/calibrations/{run_id}/export", response_class=Response, responses={
        **conflict, 200: {"content": {m: {} for m in MEDIA.values()},
                           "description": "the calibrated model as a file"}})
    async def export_model(run_id: str, who_: who, runner: runner_dep,
                           format: Annotated[Literal["urdf", "dh-csv", "toml"], Query(
                               description="urdf, dh-csv or toml")] = "urdf") -> Response:
        """The run's calibrated model (the D-H deltas, and the zero the controller's
        joints miss with the correction it holds) as a URDF, the D-H CSV or uscald's TOML
        robot model."""
        rid, cell, version = await calibrated_cell(runner, run_id)
        text = await asyncio.to_thread(export, cell, format, f"{rid}, correction version "
                                       f"{version}")
        return Response(text, media_type=MEDIA[format], headers={
            "Content-Disposition": f'attachment; filename="uscald-{rid}.{SUFFIX[format]}"'})
