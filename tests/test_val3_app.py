"""The VAL3 application cannot run here; these checks hold it to the protocol file and
the Python codec where it can be read: message types and body sizes, project files."""

from __future__ import annotations

import re
import xml.dom.minidom
from pathlib import Path

from uscald.protocols.simple_message import LAYOUTS, MsgType

APP = Path(__file__).resolve().parents[1] / "drivers" / "staubli_val3" / "uscald"


def test_every_file_is_xml_and_every_program_is_listed() -> None:
    for project in (APP / "uscald.pjx", APP / "usCorr" / "usCorr.pjx"):
        doc = xml.dom.minidom.parse(str(project))
        listed = {p.getAttribute("file") for p in doc.getElementsByTagName("Program")}
        on_disk = {p.name for p in project.parent.glob("*.pgx")}
        assert listed == on_disk, project
        for f in [*on_disk, *(d.getAttribute("file") for d in doc.getElementsByTagName("Data"))]:
            xml.dom.minidom.parse(str(project.parent / f))


def test_dispatch_accepts_exactly_the_request_sizes_of_the_spec() -> None:
    code = (APP / "dispatch.pgx").read_text()
    found = re.findall(r"l_nType == (\d+) and l_nBody == (\d+)", code)
    pairs = {(int(t), int(n)) for t, n in found}
    want = {(int(mt), layout[0].size) for mt, layout in LAYOUTS.items()}
    assert pairs == want


def test_reply_sizes_match_the_codec() -> None:
    text = "".join(p.read_text() for p in APP.glob("reply*.pgx"))
    sizes = {int(n) for n in re.findall(r"call sendFrame\(x_nType, 3, 1, (\d+)\)", text)}
    assert sizes == {8, 56, 68}  # replyEmpty, replyJoints, replyCorr (replyInts computes)
    assert LAYOUTS[MsgType.READ_JOINTS][1].size == 56
    assert LAYOUTS[MsgType.READ_CORRECTION][1].size == 68
    assert LAYOUTS[MsgType.STOP][1].size == 8
