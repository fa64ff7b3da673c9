"""The problem's ``[device]`` section: how the studio addresses a PI controller.

Every key is optional; without the section a controller is addressed with the defaults below
(one axis ``A``, output channel 1, wave generator 1 on wave table 1, record tables 1 and 2),
which are those of a single-channel E-517 with an E-505 amplifier.  Look up the ids and the limits
of another controller in its manual (``HLP?``, ``HDR?``, ``WMS?``, ``TNR?`` on the device).

=========================  =======  ============================================================
key                        default  meaning
=========================  =======  ============================================================
``axis``                   ``"A"``  the axis whose position the data recorder reads
``output_channel``         1        the piezo output channel the wave generator drives
``wave_generator``         1        wave generator id (``WGO``, ``WGC``, ``WTR``, ``WSL``)
``wave_table``             1        wave table id (``WAV``)
``position_record_table``  1        record table of the position (``DRC``)
``voltage_record_table``   2        record table of the output voltage
``position_record_option`` 2        ``DRC`` option: real position of the axis (um)
``voltage_record_option``  7        ``DRC`` option: voltage of the output channel (V)
``servo_cycle_s``          [control] period_s: the controller's servo cycle (E-517: 40 us)
``max_table_points``       262144   the longest wave table the controller holds (``WMS?``)
``max_record_points``      262144   the record tables' capacity, points per table
``points_per_command``     64       wave points sent per ``WAV`` command (line length)
``safe_voltage_V``         0.0      the output voltage a stop or an error leaves the stage at
``u_min_V``, ``u_max_V``   [actuator] limits: the voltage range a table must stay inside
``timeout_s``              10.0     how long to wait for one answer or one run, s
=========================  =======  ============================================================

The wave generator holds each table point for ``rate`` servo cycles (``WTR``), so the problem's
control period must be a whole number of servo cycles; the data recorder records every
``rate`` cycles (``RTR``) too, so one recorded sample is one control period.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from studio.errors import ProblemError

__all__ = ["DeviceSpec", "parse_device"]


@dataclass(frozen=True)
class DeviceSpec:
    """How to address a PI controller (see the module docstring for every field)."""

    axis: str = "A"
    output_channel: int = 1
    wave_generator: int = 1
    wave_table: int = 1
    position_record_table: int = 1
    voltage_record_table: int = 2
    position_record_option: int = 2
    voltage_record_option: int = 7
    servo_cycle_s: float = 4e-5
    max_table_points: int = 262144
    max_record_points: int = 262144
    points_per_command: int = 64
    safe_voltage_V: float = 0.0
    u_min_V: float = -20.0
    u_max_V: float = 100.0
    timeout_s: float = 10.0

    def rate(self, period_s: float) -> int:
        """Servo cycles per control period (``WTR``/``RTR`` divider); ValueError if ``period_s``
        is not a whole number of servo cycles."""
        k = period_s / self.servo_cycle_s
        n = int(round(k))
        if n < 1 or abs(k - n) > 1e-6 * max(1.0, k):
            raise ValueError(f"the control period {period_s:g} s is not a whole number of servo "
                             f"cycles of {self.servo_cycle_s:g} s")
        return n

    def to_dict(self) -> dict:
        return asdict(self)


_INT_IDS = ("output_channel", "wave_generator", "wave_table", "position_record_table",
            "voltage_record_table", "position_record_option", "voltage_record_option")
_COUNTS = ("max_table_points", "max_record_points", "points_per_command")
_POSITIVE = ("servo_cycle_s", "timeout_s")


def parse_device(section, path: str, *, period_s: float, u_min_V: float,
                 u_max_V: float) -> DeviceSpec:
    """Validate a ``[device]`` table (``None``: every default) against the problem's control
    period and actuator limits; :class:`~studio.errors.ProblemError` naming the key otherwise."""
    def err(key, msg):
        return ProblemError(msg, where=f"{path}: device.{key}")

    section = {} if section is None else section
    if not isinstance(section, dict):
        raise ProblemError("[device] must be a table", where=f"{path}: device")
    allowed = set(DeviceSpec.__dataclass_fields__)
    for key in section:
        if key not in allowed:
            raise err(key, f"unknown key; allowed keys are {sorted(allowed)}")
    values = {"servo_cycle_s": float(period_s), "u_min_V": float(u_min_V),
              "u_max_V": float(u_max_V)}
    for key, val in section.items():
        if key == "axis":
            if not isinstance(val, str) or not val or not val.isalnum():
                raise err(key, f"expected an axis id such as \"A\" or \"1\", got {val!r}")
        elif key in _INT_IDS or key in _COUNTS:
            if isinstance(val, bool) or not isinstance(val, int) or val < (0 if key.endswith(
                    "option") else 1):
                raise err(key, f"expected a positive integer, got {val!r}")
        else:
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise err(key, f"expected a finite number, got {val!r}")
            val = float(val)
            if key in _POSITIVE and not val > 0:
                raise err(key, f"must be > 0, got {val!r}")
        values[key] = val
    spec = DeviceSpec(**values)
    if spec.u_min_V >= spec.u_max_V:
        raise err("u_min_V", "voltage range reversed: need u_min_V < u_max_V")
    if not spec.u_min_V <= spec.safe_voltage_V <= spec.u_max_V:
        raise err("safe_voltage_V", f"{spec.safe_voltage_V:g} V is outside the range "
                  f"[{spec.u_min_V:g}, {spec.u_max_V:g}] V")
    if spec.position_record_table == spec.voltage_record_table:
        raise err("voltage_record_table", "must differ from position_record_table")
    try:
        spec.rate(period_s)
    except ValueError as exc:
        raise err("servo_cycle_s", f"{exc}; make [control] period_s a multiple of it") from None
    return spec
