"""The VAL3 application cannot run here; these checks hold its structure to what a CS8/CS9
needs and to the protocol file and the codec: every task loops, one task sends on the
motion port, request and reply sizes are the codec's, every I/O result is checked,
NaN cannot pass a range check, the STOP latch, the watchdog, no floor(), a held motion
failed, the correction's one writer, the persisted data kept apart with a backup, the
task supervision in STATUS. (tests/test_val3_rules.py runs the static checker of the
rules any VAL3 source must follow.)"""

from __future__ import annotations

import importlib
import re
import sys
import xml.dom.minidom
from dataclasses import dataclass
from pathlib import Path

from uscald.protocols.simple_message import (
    LAYOUTS,
    PATH_MAX_POINTS,
    PROTOCOL_VERSION,
    SAMPLES_PER_MESSAGE,
    TICK_WRAP,
    MsgType,
    Result,
    UscaldSamples,
    UscaldState,
    checksum,
    wire_sizes,
)
from uscald.sim import controller as emu

DRIVER = Path(__file__).resolve().parents[1] / "drivers" / "staubli_val3"
APP = DRIVER / "uscald"
sys.path.insert(0, str(DRIVER))
vc = importlib.import_module("val3check")  # the VAL3 parser of the static checker
TREE = vc.Tree(DRIVER)


def _key(project: object) -> str:
    """A program's key prefix: "" for the application, else its library's name."""
    pjx: Path = project.pjx  # type: ignore[attr-defined]
    return "" if pjx.parent == APP else pjx.stem


@dataclass
class Program:
    name: str
    lib: str  # "" for the application, else the library's name (usCorr, usCrc, ...)
    code: str  # comments removed
    locals: dict[str, int]  # name -> size
    params: set[str]
    signature: list[tuple[str, str, str]]  # (name, xsi:type, use), in order
    called: list[tuple[str, tuple[str, ...]]]  # programs called: (key, arguments)

    @property
    def lines(self) -> list[str]:
        """Statements: blank lines dropped."""
        return [line.strip() for line in self.code.splitlines() if line.strip()]

    def calls(self) -> set[str]:
        return {key for key, _ in self.called}


def _programs() -> dict[str, Program]:
    out: dict[str, Program] = {}
    for proj in TREE.projects.values():
        lib = _key(proj)
        for p in proj.programs.values():
            called = []
            for c in p.calls:
                task_entry = any(t.line == c.line and t.name in vc.TASK_STATEMENTS
                                 for t in p.calls)
                if not c.is_program or task_entry:
                    continue
                target = TREE.callee(proj, c)
                if target is None:  # an unknown program: a key no program has
                    called.append((f"?{c.alias}:{c.name}", c.args))
                else:
                    prefix = _key(target[0])
                    called.append((f"{prefix}:{c.name}" if prefix else c.name, c.args))
            name = f"{lib}:{p.name}" if lib else p.name
            out[name] = Program(name, lib, p.code, p.local_sizes, set(p.params), p.signature,
                                called)
    return out


PROGRAMS = _programs()
ALL_CODE = "\n".join(p.code for p in PROGRAMS.values())


def _tasks() -> dict[str, tuple[str, bool]]:
    """Task entry program -> (task name, synchronous)."""
    code = PROGRAMS["start"].code
    out = {prog: (name, True) for name, prog in
           re.findall(r'taskCreateSync "(\w+)", [\d.]+, \w+, (\w+)\(\)', code)}
    out.update({prog: (name, False) for name, prog in
                re.findall(r'taskCreate "(\w+)", \d+, (\w+)\(\)', code)})
    return out


def _reachable(entry: str) -> set[str]:
    seen, todo = set(), [entry]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        todo += sorted(PROGRAMS[p].calls())
    return seen


def _data(dtx: Path) -> dict[str, xml.dom.minidom.Element]:
    doc = xml.dom.minidom.parse(str(dtx))
    return {d.getAttribute("name"): d for d in doc.getElementsByTagName("Data")}


def _value(dtx: Path, name: str) -> float:
    el = _data(dtx)[name].getElementsByTagName("Value")[0]
    return float(el.getAttribute("value"))


def test_every_file_is_xml_and_every_program_is_listed() -> None:
    folders = {APP, APP / "usCorr", APP / "usCrc", APP / "usPlay",
               *(DRIVER / "usData").iterdir()}
    assert set(DRIVER.rglob("*.pjx")) == {f / f"{f.name}.pjx" for f in folders}
    for project in (f / f"{f.name}.pjx" for f in folders):
        doc = xml.dom.minidom.parse(str(project))
        listed = {p.getAttribute("file") for p in doc.getElementsByTagName("Program")}
        on_disk = {p.name for p in project.parent.glob("*.pgx")}
        assert listed == on_disk, project
        for f in [*on_disk, *(d.getAttribute("file") for d in doc.getElementsByTagName("Data"))]:
            xml.dom.minidom.parse(str(project.parent / f))
    # every program called exists
    for p in PROGRAMS.values():
        assert p.calls() <= set(PROGRAMS), (p.name, p.calls() - set(PROGRAMS))


def test_every_task_body_loops() -> None:
    """A task body runs once: a synchronous task that does not loop reads one burst and
    is never scheduled again. Every task: while true ... endWhile around the whole body;
    synchronous ones end each cycle with delay(0)."""
    tasks = _tasks()
    assert {n for n, _ in tasks.values()} == {"uscaldRx", "uscaldState", "uscaldMotion"}
    for prog, (name, sync) in tasks.items():
        lines = PROGRAMS[prog].lines
        assert lines[:2] == ["begin", "while true"] and lines[-2:] == ["endWhile", "end"], name
        depth = 0
        for i, line in enumerate(lines[1:-1], start=1):
            depth += line.startswith("while ") - (line == "endWhile")
            assert depth > 0 or i == len(lines) - 2, f"{name}: loop ends at line {i}"
        if sync:
            assert lines[-3] == "delay(0)", name
        assert "return" not in lines, f"{name}: a return would end the task"


def test_one_task_sends_on_the_motion_port() -> None:
    """Two tasks writing one socket interleave frames: only the receiver sends, every
    frame from its own buffer with one sioSet, and there is no shared transmit buffer."""
    senders = {n for n, p in PROGRAMS.items() if "sioSet(siMotion" in p.code}
    assert senders
    rx, motion, state = (_reachable(p) for p in ("receiver", "motionTask", "streamState"))
    assert senders <= rx
    assert not senders & motion and not senders & state
    assert "nTx" not in _data(APP / "uscald.dtx")
    for name in senders:
        for buf in re.findall(r"sioSet\(siMotion, (\w+)\)", PROGRAMS[name].code):
            p = PROGRAMS[name]
            assert buf in p.locals or buf in p.params, (name, buf)


def test_request_sizes_are_the_codecs() -> None:
    code = PROGRAMS["dispatch"].code
    found = re.findall(r"l_nType == (\d+) and l_nBody == (\d+)", code)
    pairs = {(int(t), int(n)) for t, n in found}
    assert pairs == {(int(mt), wire_sizes(mt)[0]) for mt in LAYOUTS}
    assert re.search(rf"l_nOut\[0\] = {PROTOCOL_VERSION[0]}\s+l_nOut\[1\] = "
                     rf"{PROTOCOL_VERSION[1]}\b", code)


def test_reply_sizes_are_the_codecs_and_buffers_fit_exactly() -> None:
    """sioSet sends the whole array: each reply buffer is exactly its frame."""
    sizes = set()
    for name, p in PROGRAMS.items():
        for buf, n in re.findall(r"call sendFrame\((\w+), \w+, (\d+)\)", p.code):
            assert p.locals[buf] == 16 + int(n), (name, buf)
            sizes.add(int(n))
    assert sizes == {wire_sizes(mt)[1] for mt in LAYOUTS}
    # the state frames, each with one sioSet whose count is checked against its size
    st = PROGRAMS["streamState"]
    for buf, n in re.findall(r"sioSet\(siState, (\w+)\) == (\d+)", st.code):
        assert st.locals[buf] == int(n)
    assert st.locals["l_nTx3"] == 16 + UscaldState.FORMAT.size + 4
    assert "l_nHdr[1] = 65112" in st.code and int(MsgType.USCALD_STATE) == 65112


def test_every_io_result_is_checked() -> None:
    """sioGet / sioSet / fromBinary / sioCtrl / libLoad / libSave return what happened:
    none is a bare statement whose result is dropped."""
    for name, p in PROGRAMS.items():
        for line in p.lines:
            for fn in ("sioGet(", "sioSet(", "fromBinary(", "sioCtrl(", "libLoad(",
                       "libSave("):
                if fn in line:
                    assert not line.startswith(fn) and not re.match(r"\w+:" + re.escape(fn),
                                                                    line), (name, line)


def test_loads_on_a_cs8_cs9() -> None:
    """No floor() (VAL3 has roundDown); libLoad takes the library's folder; socket
    timeouts set by the application, checked, and not 0 (a blocking sioGet)."""
    assert not any("floor(" in line for p in PROGRAMS.values() for line in p.lines)
    assert "roundDown(" in ALL_CODE
    for path in re.findall(r'libLoad\("([^"]+)"\)', ALL_CODE):
        folder = DRIVER / path
        assert folder.is_dir() and (folder / f"{folder.name}.pjx").is_file(), path
    start = PROGRAMS["start"].code
    for sio in ("siMotion", "siState"):
        assert re.search(rf'if .*sioCtrl\({sio}, "timeout", -1\) != 0', start), sio
        assert re.search(rf'if .*sioCtrl\({sio}, "nagle", false\) != 0', start), sio
    assert "timeout 0" not in (DRIVER / "README.md").read_text()
    # streamState sends only with a client connected and checks every sioSet
    st = PROGRAMS["streamState"].lines
    assert "if sioGet(siState, l_nByte) >= 0" in st
    assert st.count("clearBuffer(siState)") == 1


def test_nan_cannot_pass_a_range_check() -> None:
    """NaN fails every comparison: a check written `x <= 0 or x > 100` lets it through,
    `!(x > 0 and x <= 100)` does not. Every range check of a motion, a tool and a
    correction is in the second form, and the limits are the emulator's."""
    mt = PROGRAMS["motionTask"].code
    cap = emu.SPEED_CAP_PCT
    assert f"if !(nMoveArgs[0] > 0 and nMoveArgs[0] <= min(nSpeedCap, {cap:g}))" in mt
    assert "for l_i = 1 to nMoveArgsLen - 1" in mt
    assert (f"if !(abs(nMoveArgs[l_i]) <= sel(nMoveType == 65103, {emu.MAX_ROTATE_DEG:g}, "
            "100000))") in mt
    assert "if !(abs(x_nValues[l_i]) <= nMaxCorr)" in PROGRAMS["corrWrite"].code
    assert (f"if !(abs(l_nVals[l_i]) <= sel(l_i < 3, {emu.MAX_TOOL_OFFSET_MM:g}, "
            f"{emu.MAX_TOOL_ANGLE_DEG:g}))") in PROGRAMS["dispatch"].code
    bad = re.compile(r"if [^!].*(nMoveArgs|x_nValues|l_nVals)\[[^\]]+\]\)? *(<|>|<=|>=) ")
    for name in ("motionTask", "dispatch", "corrWrite"):
        for line in PROGRAMS[name].lines:
            assert not bad.search(line), (name, line)
    assert _value(APP / "uscald.dtx", "nSpeedCap") == emu.SPEED_CAP_PCT
    assert _value(APP / "uscald.dtx", "nMaxCorr") == emu.MAX_CORRECTION_DEG
    mdesc = _data(APP / "uscald.dtx")["mDesc"].getElementsByTagName("Value")[0]
    assert float(mdesc.getAttribute("tmax")) <= 2000 and float(mdesc.getAttribute("rmax")) <= 720


def test_stop_is_latched_and_busy_covers_an_accepted_motion() -> None:
    """STOP sets a latch before resetMotion; only accepting the next motion clears it;
    the motion task resets again after movej (a STOP between its check and movej) and
    reports STOPPED from the latch. Busy (BUSY for motions, READ_JOINTS, SET_TOOL and
    correction changes) includes a motion accepted but not yet started."""
    d = PROGRAMS["dispatch"]
    lines = d.lines
    i = lines.index("elseIf l_nType == 65104 and l_nBody == 8")
    assert lines[i + 1 : i + 3] == ["bStopReq = true", "resetMotion()"]
    clears = sorted(n for n, p in PROGRAMS.items() if "bStopReq = false" in p.code)
    assert clears == ["dispatch", "start"]  # start: before any task runs
    j = lines.index("bStopReq = false")
    assert lines[j + 1] == "bMoveReq = true"
    m = PROGRAMS["motionTask"].lines
    k = m.index("movej(l_jArm, tTool, mDesc)")
    assert m[k - 1] == "if !bStopReq" and m[k + 2 : k + 4] == ["if bStopReq", "resetMotion()"]
    assert "if bStopReq or !bConnected" in m
    assert "l_bBusy = bMoveReq or !isSettled()" in lines
    for t in (65101, 65102, 65107, 65108, 65109, 65110):
        branch = d.code.split(f"l_nType == {t} and", 1)[1].split("elseIf l_nType ==", 1)[0]
        assert "l_bBusy" in branch, t
    # STOP is replied after the motion's own reply (the receiver sends both, in order)
    rx = PROGRAMS["receiver"].lines
    assert rx.index("if bMoveDone") < rx.index("if bStopPending and !bMoveReq and isSettled()")


def test_watchdog_stops_a_motion_whose_client_is_silent() -> None:
    rx = PROGRAMS["receiver"].lines
    w = rx.index("if bMoveReq and !bMoveDone and !bStopReq and nMoveType != 65109 and "
                 f"clock() - nLastRx > min(nWatchdog, {emu.WATCHDOG_S:g})")
    assert rx[w + 1 : w + 3] == ["bStopReq = true", "resetMotion()"]
    d = PROGRAMS["dispatch"].lines
    # only a frame whose CRC matched feeds the watchdog
    assert d.index("nLastRx = clock()") > d.index("if l_nGot != l_nCrc")
    assert _value(APP / "uscald.dtx", "nWatchdog") == emu.WATCHDOG_S


def test_rotate_tool_and_joint_replies_follow_the_spec() -> None:
    """ROTATE_TOOL: pose and inverse at the corrected joints (as the emulator), with the
    branch-flip rule; a joint reply always carries the reading (no zeros)."""
    m = PROGRAMS["motionTask"].code
    assert "call liveFromArm(herej(), l_jHere)" in m
    assert "jointToPoint(tTool, world, l_jHere)" in m
    assert "pointToJoint(tTool, l_jHere, l_pGoal, l_jTrue)" in m
    assert "here(" not in m
    steps = re.findall(r"abs\(l_jTrue\.j(\d) - l_jHere\.j\1\) <= (\d+)", m)
    assert sorted(int(j) for j, _ in steps) == [1, 2, 3, 4, 5, 6]
    assert {float(v) for _, v in steps} == {emu.MAX_ROTATE_JOINT_STEP_DEG}
    rj = PROGRAMS["replyJoints"].code
    assert not re.search(r"l_nJ\[\w+\] = 0", rj)


def test_correction_history_matches_the_emulator() -> None:
    nv = PROGRAMS["newVersion"].code
    ring = re.findall(r"nVersion - (\d+) \* roundDown\(nVersion / (\d+)\)", nv)
    assert ring and {int(a) for a, b in ring} == {int(b) for a, b in ring} == {emu.HISTORY_DEPTH}
    for dtx in (APP / "uscald.dtx", *(DRIVER / "usData" / n / f"{n}.dtx"
                                      for n in ("usCorrDat", "usCorrBak"))):
        data = _data(dtx)
        assert int(data["nHistVer"].getAttribute("size")) == emu.HISTORY_DEPTH, dtx
        assert int(data["nHistCorr"].getAttribute("size")) == 6 * emu.HISTORY_DEPTH, dtx
    for prog, n in (("corrTake", 31), ("corrPut", 31)):
        assert f"for l_i = 0 to {n}" in PROGRAMS[prog].code
        assert f"for l_i = 0 to {6 * emu.HISTORY_DEPTH - 1}" in PROGRAMS[prog].code
    rb = PROGRAMS["corrRollbk"].code
    assert "sel(x_nTo == -1, nVersion - 1, x_nTo)" in rb
    assert "!(l_nTarget >= 0 and l_nTarget < nVersion)" in rb
    # the CRC is zlib's: reflected polynomial 0xEDB88320
    assert str(0xEDB88320) in PROGRAMS["usCrc:crcInit"].code


def test_calls_match_signatures_and_references_get_variables() -> None:
    """A reference parameter needs a variable (a literal or an expression cannot be
    written back); the argument count is the signature's."""
    variable = re.compile(r"[A-Za-z_][\w:.]*(\[[^\]]+\])?")
    for p in PROGRAMS.values():
        for name, got in p.called:
            callee = PROGRAMS[name]
            assert len(got) == len(callee.signature), (p.name, name, got)
            for arg, (pname, _, use) in zip(got, callee.signature, strict=True):
                if use == "reference":
                    assert variable.fullmatch(arg), (p.name, name, pname, arg)


def _writes(name: str) -> set[str]:
    """Programs that assign the data `name` (name = ..., name[i] = ...)."""
    pat = re.compile(rf"^{name}(\[[^\]]+\])? = ")
    return {n for n, p in PROGRAMS.items() if any(pat.match(line) for line in p.lines)}


def test_the_correction_has_one_writer() -> None:
    """Each program that libLoads a library gets its own copy of its data: the live
    correction lives in the application alone, written by the receiver task alone
    (newVersion, from WRITE and ROLLBACK) and taken from the disk at start; only the
    motion task saves it. The library the cell's programs load exposes toArm, fromArm
    and the version check, and nothing in it (or any library) saves."""
    for data in ("nCorrBank", "nBank", "nVersion", "nHistVer", "nHistCorr"):
        assert _writes(data) <= {"newVersion", "corrTake"}, data
    assert _writes("nPersistVer") == {"corrTake", "corrSave"}
    rx, motion, state = (_reachable(p) for p in ("receiver", "motionTask", "streamState"))
    writers = {n for n, p in PROGRAMS.items() if "call newVersion(" in p.code}
    assert writers == {"corrWrite", "corrRollbk"} and writers <= rx
    assert not writers & (motion | state)
    assert "corrTake" not in rx | motion | state and "corrTake" in _reachable("start")
    savers = {n for n, p in PROGRAMS.items() if "libSave(" in p.code}
    assert savers == {"corrSave"}
    assert "corrSave" in motion and "corrSave" not in rx | state
    public = {n.split(":", 1)[1] for n, p in PROGRAMS.items()
              if p.lib == "usCorr" and n.split(":", 1)[1] not in ("start", "stop")}
    assert public == {"toArm", "fromArm", "check"}
    for name, el in _data(APP / "usCorr" / "usCorr.dtx").items():
        assert el.getAttribute("access") == "private", name
    # every program of the application marks itself private but for start, stop and
    # the task bodies: a cell's program cannot call corrWrite
    for n in ("corrWrite", "corrRollbk", "corrSave", "newVersion", "corrTake", "corrPut"):
        assert _access(n) == "private", n


def _access(name: str) -> str:
    doc = xml.dom.minidom.parse(str(APP / f"{name}.pgx"))
    return str(doc.getElementsByTagName("Program")[0].getAttribute("access"))


def test_readers_of_the_live_correction_see_a_whole_version() -> None:
    """streamState (20 ms) and the motion task read the correction the receiver (4 ms)
    writes: newVersion fills the bank not in use and then switches nBank in one
    assignment; every reader goes through corrGet."""
    nv = PROGRAMS["newVersion"].lines
    fill = nv.index("nCorrBank[6 * l_nB + l_i] = x_nValues[l_i]")
    assert nv[nv.index("l_nB = 1 - nBank")] and nv.index("nBank = l_nB") > fill
    assert nv.index("nBankGen = nBankGen + 1") > nv.index("nBank = l_nB")
    readers = {n for n, p in PROGRAMS.items() if "nCorrBank[" in p.code}
    assert readers == {"corrGet", "newVersion", "corrTake"}
    for n in ("liveToArm", "liveFromArm", "replyCorr", "corrPut"):
        assert "call corrGet(" in PROGRAMS[n].code, n
    assert "if nBankGen != l_nGen" in PROGRAMS["corrGet"].lines


def test_a_held_motion_is_failed_not_waited_for() -> None:
    """waitEndMove waits while an e-stop, a power-off or a mode change holds the move,
    which then resumes at power-on. The motion task waits in its own loop, cancels a
    held move (resetMotion) and answers MOTION_FAILED; ready means remote automatic."""
    m = PROGRAMS["motionTask"].lines
    assert "waitEndMove()" not in m
    i = m.index("while !(isEmpty() and isSettled())")
    assert m[i + 1 : i + 6] == [
        "if !isPowered() or esStatus() != 0 or workingMode() != 4", "resetMotion()",
        "l_bHeld = true", "endIf", "delay(0)"]
    assert "elseIf l_bHeld or !isPowered() or esStatus() != 0 or workingMode() != 4" in m
    assert m[m.index("elseIf l_bHeld or !isPowered() or esStatus() != 0 or "
                     "workingMode() != 4") + 1] == f"l_nRes = {int(Result.MOTION_FAILED)}"
    assert "workingMode() < 4" not in "\n".join(m)


def test_persist_is_a_job_of_the_motion_task_refused_while_busy() -> None:
    d = PROGRAMS["dispatch"].code
    branch = d.split("l_nType == 65109 and", 1)[1].split("elseIf l_nType ==", 1)[0]
    assert "l_nRes = 9" in branch.split("elseIf", 1)[0]  # busy first
    assert "bMoveReq = true" in branch and "libSave" not in branch
    assert "if nMoveType == 65109" in PROGRAMS["motionTask"].lines
    rx = PROGRAMS["receiver"].lines
    assert "if bConnected and nMoveType == 65109" in rx
    assert rx[rx.index("if bConnected and nMoveType == 65109") + 1] == \
        "call replyCorr(nMoveType, nMoveId, nMoveRes)"
    # backup first, then the primary: a torn save leaves one whole
    save = PROGRAMS["corrSave"].lines
    assert save.index("if corrBak:libSave() != 0") < save.index("if corrDat:libSave() != 0")
    assert save[-3:-1] == ["nPersistVer = nVersion", "x_nResult = 0"]


def test_status_supervises_the_tasks_as_the_emulator_reports_them() -> None:
    """error_code bits and in_error as PROTOCOL.md (Topics) and the emulator; each
    synchronous task reads and clears its overrun flag; a dead motion task fails its
    job instead of leaving every request BUSY."""
    fs = PROGRAMS["fetchStatus"].lines
    assert (f"l_nErr = sel(nRxOverruns > 0, {emu.ERR_RX_OVERRUN}, 0) + "
            f"sel(nStOverruns > 0, {emu.ERR_STATE_OVERRUN}, 0)") in fs
    assert (f"l_nErr = l_nErr + sel(l_nMot != 1, {emu.ERR_MOTION_TASK}, 0) + "
            "sel(l_nRx != 1, 8, 0) + sel(l_nSt != 1, 16, 0)") in fs
    assert f"x_nSt[2] = l_nErr + {emu.ERR_TASK_CODE} * max(l_nCode, 0)" in fs
    assert f"x_nSt[3] = sel(esStatus() == 0 and l_nErr < {emu.ERR_MOTION_TASK}, 0, 1)" in fs
    assert "x_nSt[5] = sel(l_nMode >= 3, 2, sel(l_nMode >= 1, 1, -1))" in fs
    for prog, flag, count in (("receiver", "bRxOverrun", "nRxOverruns"),
                              ("streamState", "bStateOverrun", "nStOverruns")):
        lines = PROGRAMS[prog].lines
        i = lines.index(f"if {flag}")
        assert lines[i + 1 : i + 3] == [f"{count} = {count} + 1", f"{flag} = false"], prog
    rx = PROGRAMS["receiver"].lines
    i = rx.index('if bMoveReq and !bMoveDone and taskStatus("uscaldMotion") != 1')
    assert rx[i + 1 : i + 4] == ["resetMotion()", f"nMoveRes = {int(Result.MOTION_FAILED)}",
                                 "bMoveDone = true"]
    assert 'l_bDead = taskStatus("uscaldMotion") != 1' in PROGRAMS["dispatch"].lines


def test_state_sequence_wraps_inside_int32() -> None:
    assert (f"nStateSeq = sel(nStateSeq < {emu.SEQUENCE_MAX}, nStateSeq + 1, 0)"
            in PROGRAMS["streamState"].lines)


def test_the_persisted_data_is_kept_apart_in_two_whole_copies() -> None:
    """Disk://usData is not part of the application (a reinstall of uscald/ does not
    touch it); its two copies are the same library; the shipped factory state is whole
    (its checksum is that of six zeros); start refuses to run without a whole copy."""
    dat, bak = (DRIVER / "usData" / n for n in ("usCorrDat", "usCorrBak"))
    for a, b in ((f"{dat.name}.dtx", f"{bak.name}.dtx"), ("start.pgx", "start.pgx"),
                 ("stop.pgx", "stop.pgx")):
        assert (dat / a).read_text() == (bak / b).read_text()
    assert (dat / "usCorrDat.pjx").read_text().replace("usCorrDat", "usCorrBak") == \
        (bak / "usCorrBak.pjx").read_text()
    assert _value(dat / "usCorrDat.dtx", "nCrc") == checksum((0.0,) * 6)
    assert set(_data(dat / "usCorrDat.dtx")) == {"nCorr", "nVer", "nCrc", "nHistVer",
                                                 "nHistCorr"}
    load = PROGRAMS["corrLoad"].code
    assert 'corrDat:libLoad("usData/usCorrDat")' in load
    assert 'corrBak:libLoad("usData/usCorrBak")' in load
    assert "l_bDat = l_nCrc == corrDat:nCrc" in load and "x_bOk = l_bDat or l_bBak" in load
    start = PROGRAMS["start"].lines
    assert start[start.index("call corrLoad(l_bOk)") + 1 : start.index("call corrLoad(l_bOk)")
                 + 4] == ["if !l_bOk", start[start.index("if !l_bOk") + 1], "return"]
    check = PROGRAMS["usCorr:check"].code
    assert 'corrDat:libLoad("usData/usCorrDat")' in check
    assert 'corrDat:libLoad("usData/usCorrBak")' in check


def test_start_clamps_the_pendant_values_and_never_powers_the_arm() -> None:
    start = PROGRAMS["start"].lines
    assert f"if !(nSpeedCap > 0 and nSpeedCap <= {emu.SPEED_CAP_PCT:g})" in start
    assert f"nSpeedCap = {emu.SPEED_CAP_PCT:g}" in start
    assert f"if !(nWatchdog >= 0.1 and nWatchdog <= {emu.WATCHDOG_S:g})" in start
    assert f"nWatchdog = {emu.WATCHDOG_S:g}" in start
    assert "enablePower" not in ALL_CODE  # README: who powers the arm
    readme = (DRIVER / "README.md").read_text()
    assert "enablePower" in readme


def test_the_player_moves_only_on_its_correction_version_and_every_target_in_range() -> None:
    """usPlay:play (a compensated joint list, uscald compensate): the persisted correction
    read and its version compared with the list's before anything moves, every target's
    encoder target range-checked before the first movej, each through usCorr's toArm,
    and the moves' end watched as the motion task does (a hold cancels, never resumes)."""
    p = PROGRAMS["usPlay:play"]
    m = p.lines
    assert p.calls() == {"usCorr:check", "usCorr:toArm"}
    check = m.index("call corr:check(l_nVer)")
    version = m.index("if l_nVer != x_nForVer")
    in_range = m.index("if !isInRange(l_jArm)")
    move = m.index("movej(l_jArm, x_tTool, x_mDesc)")
    assert check < version < in_range < move
    assert m[in_range - 1] == m[move - 1] == "call corr:toArm(x_jList[l_i], l_jArm)"
    assert m[in_range + 1 : in_range + 4] == [
        'popUpMsg("usPlay: a target is outside the travel ranges: not moved")',
        "x_nResult = -3", "return"]
    assert m[version + 1 : version + 4] == [
        'popUpMsg("usPlay: the list is for another correction version: compensate it again")',
        "x_nResult = -2", "return"]
    assert sum(line.startswith("movej(") for line in m) == 1
    assert "waitEndMove()" not in m
    w = m.index("while !(isEmpty() and isSettled())")
    assert m[w + 1 : w + 4] == ["if !isPowered() or esStatus() != 0", "resetMotion()",
                                "l_bHeld = true"]
    assert m[-2:] == ["x_nResult = x_nCount", "end"]


def test_a_path_is_checked_whole_before_its_first_movej() -> None:
    """MOVE_PATH (pathRun, a job of the motion task): speed, blend, count, every value
    finite, ready, and every point's range checked, all before the first movej, with
    the emulator's limits; the points queued blended (mPath) but the last (mDesc, blend
    off), each movej guarded by the STOP latch and reset after, no waitEndMove, the end
    polled and a hold cancelling it as for a move."""
    m = PROGRAMS["pathRun"].lines
    first_move = min(i for i, line in enumerate(m) if line.startswith("movej("))
    checks = [m.index(f"if !(nMoveArgs[0] > 0 and nMoveArgs[0] <= min(nSpeedCap, "
                      f"{emu.SPEED_CAP_PCT:g})) or !(nMoveArgs[1] >= 0 and nMoveArgs[1] <= "
                      f"{emu.MAX_BLEND_MM:g}) or !(nPathLen >= 1 and nPathLen <= "
                      f"{PATH_MAX_POINTS})"),
              m.index("if x_nRes == 0 and !(abs(nPathArgs[l_i]) <= 100000)"),
              m.index("if x_nRes == 0 and (!isPowered() or workingMode() != 4 or "
                      "esStatus() != 0)"),
              m.index("if x_nRes == 0 and !isInRange(l_jPath[l_i])")]
    assert checks == sorted(checks) and checks[-1] < first_move
    # every point's range: the loop over all of them closes before the first movej
    loop = m.index("for l_i = 0 to nPathLen - 1")
    assert loop < checks[-1] < m.index("endFor", checks[-1]) < first_move
    assert m[m.index("if x_nRes == 0 and !isInRange(l_jPath[l_i])") + 1:][:2] == [
        f"x_nRes = {int(Result.OUT_OF_LIMITS)}", "nPathPt = l_i"]
    assert m[first_move - 1 : first_move + 3] == [
        "if !bStopReq and l_i < nPathLen - 1", "movej(l_jPath[l_i], tTool, mPath)",
        "elseIf !bStopReq", "movej(l_jPath[l_i], tTool, mDesc)"]
    assert m[m.index("endFor", first_move) + 1 : m.index("endFor", first_move) + 3] == [
        "if bStopReq", "resetMotion()"]
    assert "waitEndMove()" not in m
    w = m.index("while !(isEmpty() and isSettled())")
    assert m[w + 1 : w + 4] == ["if !isPowered() or esStatus() != 0 or workingMode() != 4",
                                "resetMotion()", "l_bHeld = true"]
    assert "nPathAt = max(nPathAt, roundDown(getMoveId()) - 2)" in m
    assert m.index("nPathAt = -1") < m.index("nPathId = nMoveId") < first_move
    dtx = _data(APP / "uscald.dtx")
    blend = {n: dtx[n].getElementsByTagName("Value")[0].getAttribute("blend")
             for n in ("mPath", "mDesc")}
    assert blend == {"mPath": "joint", "mDesc": "off"}
    assert int(dtx["nPathArgs"].getAttribute("size")) == 6 * PATH_MAX_POINTS
    # the motion task runs it as a job; the receiver replies with the point, and its
    # watchdog and STOP (resetMotion in the cycle that reads it) hold for it
    mt = PROGRAMS["motionTask"].lines
    assert mt[mt.index("elseIf nMoveType == 65113") + 1:][:1] == ["call pathRun(l_nRes)"]
    assert "movej(" not in "\n".join(mt[: mt.index("elseIf nMoveType == 65113")])
    assert sum("nMoveType != 65113" in line for line in mt) == 3
    rx = PROGRAMS["receiver"].lines
    assert rx[rx.index("elseIf bConnected and nMoveType == 65113") + 1] == \
        "call replyPath(nMoveType, nMoveId, nMoveRes, nPathPt)"
    d = PROGRAMS["dispatch"].code
    branch = d.split("l_nType == 65113 and", 1)[1].split("elseIf l_nType ==", 1)[0]
    lines = [line.strip() for line in branch.splitlines() if line.strip()]
    assert lines[1:5] == ["if l_bBusy", f"call replyPath(l_nType, l_nId, {int(Result.BUSY)}, -1)",
                          "elseIf l_bDead",
                          f"call replyPath(l_nType, l_nId, {int(Result.MOTION_FAILED)}, -1)"]
    assert lines[-3:] == ["bStopReq = false", "bMoveReq = true", "endIf"]


def test_the_samples_and_the_sync_pulse_are_the_spec_and_the_emulators() -> None:
    """The receiver samples every cycle with its tick (clock() snapped to its own 4 ms
    period, wrapped as the codec unwraps), into a ring the state task sends 8 a message
    from; the sync output's edge once a period, its count and tick one value; the
    constants are the emulator's (StreamTiming) and the codec's (UscaldSamples)."""
    st = emu.StreamTiming()
    start = PROGRAMS["start"].code
    period = float(re.search(r'taskCreateSync "uscaldRx", ([\d.]+),', start).group(1))
    assert period == st.cycle_s
    rx = PROGRAMS["receiver"].lines
    assert f"l_nTick = roundDown(clock() / {period:g} + 0.5)" in rx
    assert f"l_nTick = l_nTick - {TICK_WRAP} * roundDown(l_nTick / {TICK_WRAP})" in rx
    head = rx.index("nSmpHead = nSmpHead + 1")
    assert all(rx.index(f"nSmpJ[6 * l_nSlot + {j}] = l_jTrue.j{j + 1}") < head
               for j in range(1, 6)) and rx.index("nSmpTick[l_nSlot] = l_nTick") < head
    assert "l_nSlot = nSmpHead - 16 * roundDown(nSmpHead / 16)" in rx
    assert rx.index("nSmpHead = nSmpHead + 1") < rx.index("call dispatch()")  # each cycle
    assert "dioSync = l_bEdge" in rx and "nSyncEdge = nSyncCount * 2147483648 + l_nTick" in rx
    dtx = _data(APP / "uscald.dtx")
    assert int(dtx["nSmpTick"].getAttribute("size")) == 16
    assert int(dtx["nSmpJ"].getAttribute("size")) == 96
    assert dtx["dioSync"].getAttribute("type") == "dio"
    assert _value(APP / "uscald.dtx", "nSyncPer") == st.sync_period_s
    assert "nSyncCyc = roundDown(nSyncPer / 0.004 + 0.5)" in start
    s = PROGRAMS["streamState"]
    lines = s.lines
    assert f"l_nH7[1] = {round(st.cycle_s * 1e6)}" in lines
    assert f"l_nN = min(l_nHead - l_nNext, {SAMPLES_PER_MESSAGE})" in lines
    assert f"for l_i = 0 to {SAMPLES_PER_MESSAGE - 1}" in lines
    size = UscaldSamples.SIZE + 4
    assert f"l_nHdr[0] = {12 + size}" in lines and "l_nHdr[1] = 65114" in lines
    assert int(MsgType.USCALD_SAMPLES) == 65114 and s.locals["l_nTx4"] == 16 + size
    assert f"call crc:crc32(l_nTx4, 4, {8 + size}, l_nCrc)" in lines
    assert (f'toBinary(l_nTk, 1, "-4l", l_nTx4[{16 + UscaldSamples.HEAD.size} + '
            f'{UscaldSamples.SAMPLE.size} * l_i])') in lines
    # the progress read in the order the motion task does not write it (id, then point)
    assert lines.index("l_nH7[2] = nPathId") < lines.index("l_nH7[3] = nPathAt")
