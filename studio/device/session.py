"""A connected PI controller: upload a wave table, play it, read the data recorder, stay safe.

:class:`DeviceSession` drives a controller through PIPython's ``GCSDevice`` (PI's own client,
``pip install PIPython``), addressed by the problem's ``[device]`` section
(:class:`studio.device.spec.DeviceSpec`).  One played table is one *run*:

1. checks before anything moves (:meth:`DeviceSession.check_table`): the table's length against
   ``max_table_points``, the recorded length against ``max_record_points``, every point inside
   the voltage range, finite numbers, the control period a whole number of servo cycles;
2. the wave generator stopped, the servo off (the table is an open-loop voltage), the table sent
   in bunches of ``points_per_command`` points (``WAV ... PNT``), connected (``WSL``), its cycles
   (``WGC``) and rate divider (``WTR``) set, the data recorder set to record the axis' position
   and the output channel's voltage every control period (``DRC``, ``RTR``);
3. the generator started (``WGO``); the data recorder is triggered by the start (the E-517's
   default; check ``DRT?`` on another controller); the session polls ``WGO?`` until the run ends
   (or times out), then reads both record tables (``DRR?``).

Whatever goes wrong (a GCS error, a timeout, Ctrl-C), the session leaves the stage safe: the
wave generator stopped and the output at ``safe_voltage_V`` (:meth:`DeviceSession.make_safe`),
before the error reaches the user.  A GCS error is reported as one line with the controller's
own error code and message.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from studio.device.spec import DeviceSpec
from studio.errors import StudioError

__all__ = ["DeviceSession", "Recording", "connect", "disconnect", "DeviceError"]

#: seconds between two ``WGO?`` polls while a run plays
POLL_S = 0.01


class DeviceError(StudioError):
    """The controller refused a command or did not answer (exit code 3)."""

    exit_code = 3


@dataclass
class Recording:
    """One run's data recorder: sample k is the control period ``[t_k, t_k + Ts)``.

    Attributes
    ----------
    t_s : numpy.ndarray
        Sample times from the run's start, s.
    u_V : numpy.ndarray
        The output channel's voltage, V.
    y_m : numpy.ndarray
        The axis' measured position, m (the controller reports um).
    sample_time_s : float
        The recorder's sample period from its header, s.
    """

    t_s: np.ndarray
    u_V: np.ndarray
    y_m: np.ndarray
    sample_time_s: float


def _gcs_error(exc) -> DeviceError:
    """A PIPython GCSError as one line: the controller's code and message."""
    code = getattr(exc, "val", None)
    text = str(exc).strip().replace("\n", " ")
    return DeviceError(f"the controller answered error {code}: {text}" if code is not None
                       else f"the controller connection failed: {text}")


def connect(*, tcp: str | None = None, usb: str | None = None, sim=None):
    """A PIPython ``GCSDevice`` connected over TCP (``"HOST[:PORT]"``, port 50000 by default),
    USB (``"SERIAL[:PID]"``, PIPython's pure-Python USB gateway) or to ``sim``, a running
    :class:`studio.device.server.DeviceServer` (through TCP too, so PIPython's own client code
    runs).  Exactly one of them."""
    if sum(x is not None for x in (tcp, usb, sim)) != 1:
        raise StudioError("give exactly one of --tcp HOST[:PORT], --usb SERIAL or --sim")
    try:
        from pipython import GCSDevice
        from pipython.pidevice.interfaces.pisocket import PISocket
    except ImportError:
        raise StudioError("PIPython is not installed; install it with "
                          "'pip install -e \".[device]\"' (PI's client library)") from None
    try:
        if usb is not None:
            return _connect_usb(usb, GCSDevice)
        if sim is not None:
            host, port = sim.address
        else:
            host, _, port = tcp.partition(":")
            port = int(port) if port else 50000
        gateway = PISocket(host, int(port))
        real_close = gateway.close

        def close_once():   # GCSDevice's exit and its destructor both close the socket
            if gateway.connected:
                real_close()

        gateway.close = close_once
        return GCSDevice(gateway=gateway)
    except ValueError:
        raise StudioError(f"cannot read the address {tcp or usb!r}; use HOST[:PORT] or "
                          "SERIAL[:PID]") from None
    except OSError as exc:
        raise DeviceError(f"cannot connect to {tcp or usb or 'the simulator'}: "
                          f"{exc.strerror or exc}") from None


def _connect_usb(usb: str, GCSDevice):
    """A GCSDevice on PIPython's pure-Python USB gateway (pyusb over libusb)."""
    from pipython.pidevice.interfaces.piusb import PIUSB

    serial, _, pid_text = usb.partition(":")
    try:
        pid = int(pid_text, 0) if pid_text else None
    except ValueError:
        raise StudioError(f"cannot read the USB product id {pid_text!r} of --usb {usb!r}; use "
                          "SERIAL[:PID], PID as 0x1234 or a decimal number") from None
    gateway = PIUSB()
    try:
        gateway.connect(serial, pid)
    except Exception as exc:  # noqa: BLE001 - pyusb's errors (no backend, no device) vary
        raise DeviceError(f"cannot open the USB controller {serial!r}: {exc} (PIPython's USB "
                          "gateway needs libusb and access to the device; or use --tcp)") \
            from None
    return GCSDevice(gateway=gateway)


def disconnect(device) -> None:
    """Close a device of :func:`connect` through GCSDevice's own exit, which also unregisters
    it from PIPython's class-wide connection callbacks (a device left registered is called, and
    queries its closed socket, when a later connection opens)."""
    try:
        device.__exit__(None, None, None)
    except Exception:  # noqa: BLE001 - closing after an error must not hide it
        pass


class DeviceSession:
    """Runs voltage tables on one controller (see the module docstring).

    Parameters
    ----------
    device : pipython.GCSDevice
        Connected (:func:`connect`).
    spec : DeviceSpec
        The ids and limits (``problem.device_spec()``).
    period_s : float
        The control period every table point is held for, s.
    progress : callable, optional
        Called with one line per step that takes time.
    """

    def __init__(self, device, spec: DeviceSpec, period_s: float, progress=None):
        self.device, self.spec, self.period_s = device, spec, float(period_s)
        self.progress = progress or (lambda msg: None)
        self.rate = spec.rate(self.period_s)
        self.identity = self._call(device.qIDN).strip()

    # -- safety ------------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.make_safe()
        return False

    def make_safe(self) -> None:
        """Stop the wave generator and set the output to ``safe_voltage_V``; never raises (it
        runs while another error is on its way to the user)."""
        s = self.spec
        for call in (lambda: self.device.WGO(s.wave_generator, 0),
                     lambda: self.device.SVA(s.axis, s.safe_voltage_V)):
            try:
                call()
            except Exception:  # noqa: BLE001 - best effort, the first error is the user's
                pass

    def _call(self, fn, *args):
        from pipython import GCSError

        try:
            return fn(*args)
        except GCSError as exc:
            raise _gcs_error(exc) from None
        except OSError as exc:
            raise DeviceError(f"the connection to the controller failed: {exc}") from None

    # -- checks ------------------------------------------------------------------------------
    def check_table(self, table_V, cycles: int = 1) -> np.ndarray:
        """The table as float64 after the checks that run before anything moves; StudioError
        naming the limit and its ``[device]`` key otherwise."""
        s = self.spec
        v = np.asarray(table_V, dtype=float)
        if v.ndim != 1 or v.size < 2:
            raise StudioError(f"a wave table is a list of at least 2 voltages, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise StudioError(f"the wave table has {int(np.sum(~np.isfinite(v)))} non-finite "
                              "point(s); nothing was sent")
        if v.size > s.max_table_points:
            raise StudioError(f"the wave table has {v.size} points, more than the controller "
                              f"holds ([device] max_table_points = {s.max_table_points}); "
                              "shorten the horizon; nothing was sent")
        if int(cycles) < 1:
            raise StudioError("cycles must be at least 1 (the simulator and the studio never "
                              "play a table endlessly)")
        if v.size * int(cycles) > s.max_record_points:
            raise StudioError(f"{int(cycles)} cycles of {v.size} points are more than the data "
                              f"recorder holds ([device] max_record_points = "
                              f"{s.max_record_points}); play fewer cycles; nothing was sent")
        lo, hi = float(np.min(v)), float(np.max(v))
        if lo < s.u_min_V or hi > s.u_max_V:
            raise StudioError(f"the wave table spans [{lo:.4g}, {hi:.4g}] V, outside the device's "
                              f"[{s.u_min_V:g}, {s.u_max_V:g}] V ([device] u_min_V, u_max_V); "
                              "nothing was sent")
        return v

    # -- a run -------------------------------------------------------------------------------
    def upload(self, table_V) -> None:
        """Stop the generator, switch the servo off and send the table (checked first)."""
        from pipython import pitools

        s = self.spec
        v = self.check_table(table_V)
        self._call(self.device.WGO, s.wave_generator, 0)
        self._call(self.device.SVO, s.axis, False)
        self.progress(f"sending {v.size} wave points to table {s.wave_table}")
        self._call(pitools.writewavepoints, self.device, s.wave_table, [float(x) for x in v],
                   s.points_per_command)
        self.n_points = v.size

    def play(self, table_V, cycles: int = 1) -> Recording:
        """Upload ``table_V`` (V, one point per control period), play it ``cycles`` times and
        return the recorder's voltage and position over the run."""
        s, dev = self.spec, self.device
        v = self.check_table(table_V, cycles)
        with self:
            self.upload(v)
            n = v.size * int(cycles)
            self._call(dev.WSL, s.wave_generator, s.wave_table)
            self._call(dev.WGC, s.wave_generator, int(cycles))
            self._call(dev.WTR, s.wave_generator, self.rate, 0)
            self._call(dev.RTR, self.rate)
            self._call(dev.DRC, [s.position_record_table, s.voltage_record_table],
                       [s.axis, str(s.output_channel)],
                       [s.position_record_option, s.voltage_record_option])
            self.progress(f"playing {int(cycles)} cycle(s) of {v.size} points "
                          f"({n * self.period_s:.3g} s)")
            self._call(dev.WGO, s.wave_generator, 1)
            self._wait(n * self.period_s)
            return self._read(n)

    def _wait(self, duration_s: float) -> None:
        s = self.spec
        deadline = time.monotonic() + duration_s + s.timeout_s
        while self._call(self.device.qWGO, s.wave_generator)[s.wave_generator]:
            if time.monotonic() > deadline:
                raise DeviceError(f"the wave generator still runs {s.timeout_s:g} s after the "
                                  "run should have ended ([device] timeout_s); stopped it")
            time.sleep(POLL_S)

    def _read(self, n: int) -> Recording:
        s = self.spec
        tables = [s.position_record_table, s.voltage_record_table]
        header = self._call(self.device.qDRR, tables, 1, n)
        deadline = time.monotonic() + s.timeout_s + n * 1e-4
        while True:
            state = self._call(lambda: self.device.bufstate)
            if state is True:
                break
            if time.monotonic() > deadline:
                raise DeviceError(f"reading {n} recorded points timed out ([device] timeout_s)")
            time.sleep(POLL_S)
        data = self.device.bufdata
        if len(data) != 2 or any(len(col) != n for col in data):
            raise DeviceError(f"the data recorder returned {[len(c) for c in data]} points per "
                              f"table, expected {n} in each of tables {tables}")
        dt = float(header.get("SAMPLE_TIME", self.period_s))
        if abs(dt - self.period_s) > 1e-6 * self.period_s:
            raise DeviceError(f"the data recorder's sample time {dt:g} s is not the control "
                              f"period {self.period_s:g} s; check the RTR divider")
        return Recording(t_s=np.arange(n) * self.period_s, u_V=np.asarray(data[1], float),
                         y_m=np.asarray(data[0], float) * 1e-6, sample_time_s=dt)
