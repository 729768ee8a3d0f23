"""Pulser-receiver: the real client (pyserial, socket:// URL) against the emulator."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest
from fakes.flaky_serial import FlakySerial

from uscald.devices.pulser import (
    PulserError,
    PulserReceiver,
    PulserSettings,
    PulserTimeoutError,
)
from uscald.sim.pulser import PulserEmulator
from uscald.sim.world import CellWorld


@pytest.fixture
async def rig(robot, cell) -> AsyncIterator[tuple]:  # type: ignore[no-untyped-def,type-arg]
    world = CellWorld.build(robot, cell, seed=0)
    emu = PulserEmulator(world)
    await emu.start()
    host, port = emu.url.removeprefix("socket://").split(":")
    flaky = FlakySerial(host, int(port), seed=1)
    await flaky.start()
    client = PulserReceiver(PulserSettings(flaky.url, timeout_s=0.3))
    yield world, emu, flaky, client
    await client.close()
    await flaky.close()
    await emu.close()


async def test_identity_and_settings_verified(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    assert (await client.open()).startswith("uscald,PR-SIM")
    got = await client.configure({"EN": 52, "DA": 50, "PR": 2000, "GN": 32.5, "HP": 1,
                                  "LP": 10, "TR": "INT"})
    assert got == {"EN": "52", "DA": "50", "PR": "2000", "GN": "32.5", "HP": "1",
                   "LP": "10", "TR": "INT"}
    assert world.pulser["GN"] == "32.5"
    assert await client.query("PR") == "2000"


async def test_refusals_name_the_setting(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    with pytest.raises(PulserError, match=r"GN 32.3: not in -20.0..60.0 in steps of 0.5"):
        await client.set("GN", 32.3)
    with pytest.raises(PulserError,
                       match=r"pulser-receiver socket://127.0.0.1:\d+: setting 'XX': not one of"):
        await client.set("XX", 1)
    assert emu.answer(b"GN 32.3") == "ER 2"  # the device refuses too, not rounds
    assert emu.answer(b"ZZ 1") == "ER 1"
    assert emu.answer(b"GN") == "ER 3"
    assert emu.answer(b"GN 1 2") == "ER 3"


async def test_a_command_of_32_characters_is_sent_one_longer_refused_unsent(rig) -> None:  # type: ignore[no-untyped-def]
    """The device's line is 32 characters at most (pulser_ascii.MAX_LINE): the bound itself
    reaches it, one more is refused before sending (mutation testing, issue 21: the bound
    had no test)."""
    world, emu, flaky, client = rig
    await client.open()
    lines = emu.lines
    assert await client.transact("ZZ " + "1" * 29) == "ER 1"  # sent: an unknown mnemonic
    assert emu.lines == lines + 1
    with pytest.raises(PulserError, match=r"command 'ZZ 1{30}' longer than 32 characters"):
        await client.transact("ZZ " + "1" * 30)
    assert emu.lines == lines + 1


async def test_verify_catches_a_device_that_does_not_apply(rig, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    real = emu.answer

    def forgetful(raw: bytes) -> str:
        if raw.startswith(b"GN "):
            return "OK"  # acknowledges, applies nothing
        return real(raw)

    monkeypatch.setattr(emu, "answer", forgetful)
    from uscald.devices.pulser import PulserVerifyError

    with pytest.raises(PulserVerifyError, match=r"gain \(GN\) written 40.0, read back 20.0"):
        await client.set("GN", 40)


async def test_late_replies_within_timeout(rig) -> None:  # type: ignore[no-untyped-def]
    """Replies late (the line delays 0.1 s each way) are waited for, up to the client's
    timeout: one far longer than the delay (a loaded machine adds its own to the 0.2 s,
    and could outlast the rig's 0.3 s). A client that gave up within 0.1 s fails here
    (tried: 0.09 s; at 0.15 s its second try takes the first's late reply)."""
    world, emu, flaky, _ = rig
    client = PulserReceiver(PulserSettings(flaky.url, timeout_s=10.0))
    await client.open()
    try:
        flaky.late(0.1)
        assert await client.set("GN", 30) == "30.0"
        assert client.bad_replies == 0
    finally:
        await client.close()


async def test_silent_device_times_out(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    flaky.silent()
    with pytest.raises(PulserTimeoutError, match=r"no reply to 'GN\?' within 0.3 s"):
        await client.query("GN")
    flaky.healthy()
    assert await client.query("GN") == "20.0"  # back when the line is


async def test_garbled_replies_are_counted_and_never_accepted(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    flaky.garbled(0.3)
    ok = 0
    for _ in range(20):
        try:
            assert await client.set("GN", 25) == "25.0"
            ok += 1
        except PulserError:
            pass
    flaky.healthy()
    assert client.bad_replies > 0
    assert await client.query("GN") == "25.0"
    assert ok < 20


async def test_over_a_raw_pty(robot, cell) -> None:  # type: ignore[no-untyped-def]
    """The emulator on a pseudo-terminal, as on a serial device path: it sets the slave
    raw, so the CR that ends each line arrives as CR."""
    import termios

    world = CellWorld.build(robot, cell, seed=0)
    emu = PulserEmulator(world)
    path = await emu.start_pty()
    assert emu._pty is not None
    attrs = termios.tcgetattr(emu._pty[1])
    assert not attrs[0] & termios.ICRNL and not attrs[3] & termios.ICANON
    client = PulserReceiver(PulserSettings(path, timeout_s=0.5))
    try:
        assert (await client.open()).startswith("uscald")
        assert await client.set("PR", 2500) == "2500"
    finally:
        await client.close()
        await emu.close()


async def test_split_bytes_reassembled(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    flaky.faults.split = True
    assert await client.set("LP", 20) == "20"


async def test_link_cut_then_reopened(rig) -> None:  # type: ignore[no-untyped-def]
    """The line is cut (socket:// gone): the call fails naming the port, the next one
    reopens the port and works."""
    world, emu, flaky, client = rig
    await client.open()
    flaky.cut()
    with pytest.raises(PulserError, match=r"pulser-receiver socket://127.0.0.1:\d+: "):
        for _ in range(3):  # the first write may still land in the socket's buffer
            await client.query("GN")
    assert await client.set("GN", 21.5) == "21.5"
    assert client.reopens == 1


def _port_threads() -> list[str]:
    import threading

    return [t.name for t in threading.enumerate() if t.name.startswith("pulser")]


async def test_close_returns_after_the_port_thread_has_ended(rig) -> None:  # type: ignore[no-untyped-def]
    """close() waits for the worker thread (a call in progress included), so nothing of
    the client outlives it. (pyserial's socket:// close sleeps 0.3 s: 10 rounds.)"""
    world, emu, flaky, client = rig
    assert _port_threads() == []
    for _ in range(10):
        c = PulserReceiver(PulserSettings(emu.url, timeout_s=0.3))
        await c.open()
        assert await c.query("PR")
        assert _port_threads() != []
        await c.close()
        assert _port_threads() == []


async def test_a_closed_client_opens_again(rig) -> None:  # type: ignore[no-untyped-def]
    world, emu, flaky, client = rig
    await client.open()
    await client.close()
    assert (await client.open()).startswith("uscald,PR-SIM")
    assert await client.set("GN", 24) == "24.0"
