"""The drive's status words: ``OST`` (operation status register) and ``GST`` (the 7 flags of the
predecessor models), decoded for the host and encoded for the emulator (manual §5.2, §5.5)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

# OST bit numbers (binary coded, LSB = bit 0); bits 8..12 are the status inputs 1..5
OST_BITS = {"homing_running": 0, "program_running": 1, "program_delay": 2, "program_notify": 3, "current_limiting": 4,
            "deviation_error": 5, "overvoltage": 6, "overtemperature": 7, "position_attained": 16}
OST_INPUTS_SHIFT, OST_INPUTS_MASK = 8, 0x1F
# GST characters, left to right
GST_FLAGS = ("position_control", "velocity_from_analog_or_pwm", "velocity_from_pwm", "enabled", "target_reached",
             "limit_switch_positive_edge", "limit_switch_high")


@dataclass(frozen=True)
class OperationStatus:
    """``OST`` (manual §5.5, binary coded, LSB = bit 0)."""

    raw: int
    homing_running: bool  # bit 0
    program_running: bool  # bit 1
    program_delay: bool  # bit 2
    program_notify: bool  # bit 3
    current_limiting: bool  # bit 4
    deviation_error: bool  # bit 5
    overvoltage: bool  # bit 6
    overtemperature: bool  # bit 7
    inputs: int  # bits 8..12: status inputs 1..5
    position_attained: bool  # bit 16

    FAULT_BITS = ("deviation_error", "overvoltage", "overtemperature")

    @classmethod
    def decode(cls, raw: int) -> "OperationStatus":
        flags = {name: bool(raw >> bit & 1) for name, bit in OST_BITS.items()}
        return cls(raw=raw, inputs=(raw >> OST_INPUTS_SHIFT) & OST_INPUTS_MASK, **flags)

    @staticmethod
    def encode(inputs: int = 0, **flags: bool) -> int:
        """The register value with the named bits set (names as :data:`OST_BITS`)."""
        raw = (int(inputs) & OST_INPUTS_MASK) << OST_INPUTS_SHIFT
        for name, on in flags.items():
            raw |= bool(on) << OST_BITS[name]
        return raw

    @property
    def faults(self) -> list[str]:
        """The set bits that forbid streaming (current limiting is a warning, not a fault)."""
        return [name for name in self.FAULT_BITS if getattr(self, name)]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["faults"] = self.faults
        return d


def decode_gst(text: str) -> dict:
    """``GST``: 7 characters '0'/'1', left to right (manual §5.2)."""
    s = text.strip()
    if len(s) < 7 or set(s[:7]) - {"0", "1"}:
        raise ValueError(f"GST answer {text!r} is not 7 binary digits")
    return {name: c == "1" for name, c in zip(GST_FLAGS, s[:7])}


def encode_gst(**flags: bool) -> str:
    """The ``GST`` answer with the named flags set (names as :data:`GST_FLAGS`)."""
    unknown = set(flags) - set(GST_FLAGS)
    if unknown:
        raise ValueError(f"unknown GST flags {sorted(unknown)}")
    return "".join("1" if flags.get(name) else "0" for name in GST_FLAGS)
