"""The daemon's config: every error at once (`uscald check-config`), environment
overrides, no listening beyond loopback without a token, the systemd unit."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from uscald.cli import main
from uscald.config import ConfigError
from uscald.service.settings import load_settings

ROOT = Path(__file__).resolve().parent.parent

BAD = """
[server]
port = 70000
colour = "blue"
[devices]
mode = "wireless"
[devices.pulser]
baud = 9600
[calibration]
fine_poses = 1
[apply]
auto_max_offset_deg = -1
"""


def test_a_malformed_config_names_every_bad_field_at_once(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(BAD)
    assert main(["check-config", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("uscald: error: 6 errors: ")
    for field in ("server.port", "server.colour", "devices.mode", "devices.pulser.baud",
                  "calibration.fine_poses", "apply.auto_max_offset_deg"):
        assert f"{cfg}: {field}: " in err, field
    assert "70000" in err and "'wireless'" in err


def test_the_shipped_configs_check(capsys) -> None:  # type: ignore[no-untyped-def]
    for name in ("emulated.toml", "emulated-external.toml"):
        assert main(["check-config", "--config", str(ROOT / "config" / name)]) == 0
    assert capsys.readouterr().err == ""


def test_environment_overrides_and_state_directory(tmp_path: Path) -> None:
    s = load_settings(ROOT / "config" / "emulated.toml", {
        "USCALD_SERVER__PORT": "8123", "USCALD_DEVICES__EMULATED__NOISE": "none",
        "USCALD_API_TOKEN": "sekrit", "STATE_DIRECTORY": f"{tmp_path}:/elsewhere"})
    assert s.server.port == 8123 and s.devices.emulated.noise == "none"
    assert s.api_token() == "sekrit" and s.state.directory == tmp_path
    with pytest.raises(ConfigError, match=r"server\.port: Input should be a valid integer"):
        load_settings(ROOT / "config" / "emulated.toml", {"USCALD_SERVER__PORT": "eighty"})
    with pytest.raises(ConfigError, match=r"server\.bogus: Extra inputs"):
        load_settings(ROOT / "config" / "emulated.toml", {"USCALD_SERVER__BOGUS": "1"})


def test_no_listening_beyond_loopback_without_a_token(tmp_path: Path) -> None:
    cfg = ROOT / "config" / "emulated.toml"
    with pytest.raises(ConfigError, match="beyond loopback"):
        load_settings(cfg, {"USCALD_SERVER__HOST": "0.0.0.0"})
    assert load_settings(cfg, {"USCALD_SERVER__HOST": "::1"}).api_token() is None
    tok = tmp_path / "token"
    tok.write_text("from-a-file\n")
    s = load_settings(cfg, {"USCALD_SERVER__HOST": "0.0.0.0",
                            "USCALD_SERVER__TOKEN_FILE": str(tok)})
    assert s.api_token() == "from-a-file"
    # serve refuses too, in one line
    r = subprocess.run([sys.executable, "-m", "uscald", "serve", "--config", str(cfg),
                        "--host", "0.0.0.0"], capture_output=True, text=True, timeout=60,
                       env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 2 and "beyond loopback" in r.stderr and r.stderr.count("\n") == 1


def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        if os.environ.get("CI"):  # .ci/run installs it: its absence there is a failure
            pytest.fail("systemd-analyze is missing in CI")
        pytest.skip("systemd-analyze is not installed here")
    exe = shutil.which("uscald") or str(Path(sys.executable).parent / "uscald")
    unit = tmp_path / "uscald.service"  # the unit as installed, uscald where it is here
    unit.write_text((ROOT / "config" / "systemd" / "uscald.service").read_text()
                    .replace("/usr/local/bin/uscald", exe))
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout + r.stderr == "", r.stdout + r.stderr
    text = unit.read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=uscald",
                 "StateDirectory=uscald", "ProtectSystem=strict", "NoNewPrivileges=yes"):
        assert line in text
