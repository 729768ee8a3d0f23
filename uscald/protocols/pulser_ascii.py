"""The pulser-receiver's ASCII command set (drivers/pulser/COMMANDS.md). Pure codec."""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal

TERMINATOR = b"\r"
MAX_LINE = 32


@dataclass(frozen=True)
class Setting:
    mnemonic: str
    name: str
    unit: str
    choices: tuple[str, ...] = ()  # the allowed values, as printed
    lo: Decimal | None = None
    hi: Decimal | None = None
    step: Decimal | None = None
    read_only: bool = False  # a reading (query only): setting it is ER 1

    def parse_value(self, text: str) -> str:
        """The canonical printed form of `text`, or ValueError if not allowed."""
        if self.choices:
            t = text.strip().upper()
            for c in self.choices:
                if t == c.upper() or _same_number(t, c):
                    return c
            raise ValueError(f"{self.mnemonic} {text!r}: not one of {', '.join(self.choices)}")
        assert self.lo is not None and self.hi is not None and self.step is not None
        try:
            d = Decimal(text.strip())
        except ArithmeticError:
            raise ValueError(f"{self.mnemonic} {text!r}: not a number") from None
        if not d.is_finite() or d < self.lo or d > self.hi or (d - self.lo) % self.step != 0:
            raise ValueError(f"{self.mnemonic} {text}: not in {self.lo}..{self.hi} "
                             f"in steps of {self.step}")
        return str(d.quantize(self.step))

    def query_reply(self, value: str) -> str:
        return f"{self.mnemonic} {value}" + (f" {self.unit}" if self.unit else "")


def _same_number(a: str, b: str) -> bool:
    try:
        return Decimal(a) == Decimal(b)
    except ArithmeticError:
        return False


SETTINGS: dict[str, Setting] = {
    s.mnemonic: s
    for s in (
        Setting("EN", "pulse energy", "uJ", ("13", "26", "52", "104")),
        Setting("DA", "damping", "ohm", ("15", "17", "20", "25", "34", "50", "100", "500")),
        Setting("PR", "pulse repetition frequency", "Hz", lo=Decimal(100), hi=Decimal(5000),
                step=Decimal(100)),
        Setting("GN", "gain", "dB", lo=Decimal("-20.0"), hi=Decimal("60.0"),
                step=Decimal("0.5")),
        Setting("HP", "high-pass filter", "MHz", ("0", "1", "5")),
        Setting("LP", "low-pass filter", "MHz", ("3", "10", "20", "35")),
        Setting("TR", "trigger source", "", ("INT", "EXT")),
        Setting("WT", "water temperature", "C", lo=Decimal("-10.0"), hi=Decimal("99.9"),
                step=Decimal("0.1"), read_only=True),
    )
}

# The settings RS restores (WT is a reading, not a setting).
FACTORY = {"EN": "26", "DA": "50", "PR": "1000", "GN": "20.0", "HP": "1", "LP": "10",
           "TR": "INT"}

ERR_UNKNOWN, ERR_VALUE, ERR_SYNTAX = 1, 2, 3


class PulserReplyError(ValueError):
    """A reply line that is none of the forms of the command set."""


def parse_query_reply(mnemonic: str, line: str) -> str:
    """`GN 32.5 dB` -> '32.5' (checked against the mnemonic and the unit)."""
    s = SETTINGS[mnemonic]
    parts = line.split()
    want = 2 + (1 if s.unit else 0)
    if len(parts) != want or parts[0] != mnemonic or (s.unit and parts[2] != s.unit):
        raise PulserReplyError(f"reply {line!r} to {mnemonic}? is not '{s.query_reply('<v>')}'")
    try:
        return s.parse_value(parts[1])
    except ValueError:
        raise PulserReplyError(f"reply {line!r} to {mnemonic}?: value not allowed") from None


def parse_ack(line: str) -> int:
    """0 for OK, the error code for ER n; PulserReplyError otherwise."""
    if line == "OK":
        return 0
    parts = line.split()
    if len(parts) == 2 and parts[0] == "ER" and parts[1] in ("1", "2", "3"):
        return int(parts[1])
    raise PulserReplyError(f"reply {line!r} is neither OK nor ER <code>")
