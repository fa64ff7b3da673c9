"""A PI piezo controller (E-517-like, GCS 2.0 ASCII) with the problem's simulated stage behind it.

:class:`SimulatedController` is the controller's command interpreter without any transport:
:meth:`SimulatedController.handle` takes one command line and returns the answer text (GCS line
endings: every line of a multi-line answer but the last ends with ``" \\n"``), or None for a set
command.  :mod:`studio.device.server` serves it over TCP so that PI's own client (PIPython's
``GCSDevice`` over ``PISocket``) drives it unmodified.

What it implements (GCS 2 syntax): ``*IDN? CSV? ERR? HLP? SAI? SVO SVO? SVA SVA? VOL? POS?``,
``WAV <t> X|& PNT <first> <n> <values>``, ``WMS? WSL WSL? WGC WGC? WTR WTR? WOS WOS? WGO WGO?``,
``RTR RTR? DRC DRC? TNR? DRL? DRR? STP`` and the single character ``#24`` (stop all).  A query
always gets an answer; a query that fails answers an empty line and sets the error (so that a
client reading it sees the error at its ``ERR?``).  ``ERR?`` returns the code of the last error
and resets it to 0; a command with an error has no effect (``STP`` stops and sets error 10, as
PI's controllers do).  The codes are PI's:

====  ======================================  ===========================================
code  name (PI's list)                        when
====  ======================================  ===========================================
1     PARAM_SYNTAX                            a malformed or missing argument
2     UNKNOWN_COMMAND                         a command outside the subset above
10    STOP                                    ``STP``, ``#24``
15    INVALID_AXIS_IDENTIFIER                 an axis other than the ``[device]`` axis
17    PARAM_OUT_OF_RANGE                      a value or id out of range (rates, cycles,
                                              wave table, output channel, ``DRR?`` range)
24    PARAM_NR                                ``WAV``: ``n`` differs from the values sent
34    CMD_NOT_ALLOWED_FOR_STAGE               ``SVO 1``: the simulated stage is open loop
57    INVALID_RECORDER_CHAN                   no such record table
58    INVALID_RECORDER_SRC_OPT                a ``DRC`` option other than off, position,
                                              voltage
59    INVALID_RECORDER_SRC_CHAN               a ``DRC`` source that is not the option's
                                              axis or output channel
67    WAVE_TOO_LARGE                          a table longer than ``WMS?``
73    WAVE_GENERATOR_ACTIVE                   changing the generator, its table, the output
                                              or the recorder while it runs
75    NO_WAVE_SELECTED                        ``WGO`` start without a table (``WSL``)
77    NOT_ENOUGH_RECORDED_DATA                ``DRR?`` of points not (yet) recorded
302   VOLTAGE_OUT_OF_LIMITS                   ``SVA`` outside ``[u_min_V, u_max_V]``
400   WAV_INDEX_ERROR                         no such wave generator
401   WAV_NOT_DEFINED                         ``WGO`` start with an empty table
402   WAV_TYPE_NOT_SUPPORTED                  a ``WAV`` type other than ``PNT``
406   WGO_BIT_NOT_SUPPORTED                   a ``WGO`` mode other than 0 and 1
555   UNKNOWN_ERROR                           the simulation of a run failed
====  ======================================  ===========================================

A run (``WGO <gen> 1``) needs a connected, non-empty table, ``WGC`` cycles >= 1 (0, endless,
is refused: the simulator cannot run forever), ``WTR`` rate times the servo cycle equal to the
problem's control period (the simulator runs the studio's model at that period) and
interpolation 0, and an ``RTR`` rate that is a multiple of it.  It plays the table plus the
``WOS`` offset ``cycles`` times, one point per control period, through the studio's closed-loop
simulation of the problem's truth plant in the chosen scenario, by the code path of the
studio's ILC trials (:class:`studio.learning.ilc._Trials`: the ``"ff"`` table host of
:func:`studio.controllers.registry.with_table_feedforward`), so that a run of the problem's
horizon table gives exactly the numbers of a simulated trial.  The sensor-noise seed of run
``j`` (``j = 0, 1, ...`` counting the runs since the simulator was made) is
``studio.learning.ilc.trial_seed(seed, j)``, ``seed`` defaulting to the problem's: a host that
runs the studio's ILC against the simulator sees exactly the noise of ``studio tune ilc``'s
trials.

The start triggers the data recorder: every ``RTR / WTR``-th point from the run's first, up to
``max_record_points`` per table; the position option records the simulated sensor reading
(``y``, um), the voltage option the voltage applied to the stage (``u``, V: after the DAC,
the amplifier's clip and the loop's computation delay, so it is the table delayed and
quantised, not the table's decimal text).  Numbers are written with Python's ``repr``
(the shortest text that reads back to the same double).

The module is long because it is one state machine: the command interpreter, the run and the
data recorder share their state, and the protocol's table of errors stays in one place.

Simplifications, each a difference from a real stage and controller:

- every run starts from rest: the stage relaxed and the hysteresis state zero, whatever ran
  before (a real stage keeps a hysteresis remnant and creeps between runs);
- ``SVA`` sets the held output voltage (``VOL?``) without moving the simulated stage;
- after a run the output holds the last voltage applied (``VOL?``) and ``POS?`` the last
  recorded position; the next run still starts from rest;
- one axis, one output channel, one wave generator and one wave table (the ``[device]`` ids);
- a run is simulated in a background thread (the answer to ``WGO`` does not wait for it);
  ``realtime=True``: ``WGO?`` reports 1 until the run's duration has passed in wall time since
  the start (or its simulation finished, whichever is later), and only the points whose time
  has passed are recorded (``DRL?``); a stop (``WGO <gen> 0``, ``STP``, ``#24``) keeps the
  points played so far.  ``realtime=False``: a run is over, and all its points recorded, as
  soon as it is simulated.  A failed simulation sets error 555 once the run is over.
  :meth:`SimulatedController.wait` waits for the end of a run (for in-process use).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

__all__ = ["SimulatedController", "GCSCommandError", "split_commands", "STOP_ALL"]

#: the single-character stop-all command (PIPython's ``StopAll`` sends ``chr(24)``)
STOP_ALL = chr(24)

# GCS error codes (PI's names, pipython.pidevice.gcserror)
PARAM_SYNTAX, UNKNOWN_COMMAND, STOP, INVALID_AXIS, PARAM_OUT_OF_RANGE = 1, 2, 10, 15, 17
PARAM_NR, CMD_NOT_ALLOWED_FOR_STAGE = 24, 34
INVALID_RECORDER_TABLE, INVALID_RECORDER_OPTION, INVALID_RECORDER_SOURCE = 57, 58, 59
WAVE_TOO_LARGE, WAVE_GENERATOR_ACTIVE, NO_WAVE_SELECTED, NOT_ENOUGH_RECORDED_DATA = 67, 73, 75, 77
VOLTAGE_OUT_OF_LIMITS, WAV_INDEX_ERROR, WAV_NOT_DEFINED, WAV_TYPE_NOT_SUPPORTED = 302, 400, 401, 402
WGO_BIT_NOT_SUPPORTED, UNKNOWN_ERROR = 406, 555

#: record tables the simulator has at least (``TNR?``)
MIN_RECORD_TABLES = 4

_HELP = (("*IDN?", "identification"), ("CSV?", "GCS syntax version"),
         ("ERR?", "last error code (resets it)"), ("HLP?", "this list"), ("SAI?", "axis ids"),
         ("SVO <axis> 0", "servo off (open loop only)"), ("SVO? [<axis>]", "servo state"),
         ("SVA <axis> <V>", "open-loop output voltage"), ("SVA? [<axis>]", "held voltage"),
         ("VOL? [<ch>]", "output voltage, V"), ("POS? [<axis>]", "last recorded position, um"),
         ("WAV <t> X|& PNT <first> <n> <V>...", "write or append wave table points, V"),
         ("WMS? [<t>]", "wave table capacity, points"), ("WSL <gen> <t>", "connect a table"),
         ("WSL? [<gen>]", "connected table"), ("WGC <gen> <cycles>", "cycles of a run"),
         ("WGC? [<gen>]", "cycles"), ("WTR <gen> <rate> 0", "servo cycles per table point"),
         ("WTR? [<gen>]", "rate and interpolation"), ("WOS <gen> <V>", "output offset, V"),
         ("WOS? [<gen>]", "output offset"), ("WGO <gen> 0|1", "stop or start the generator"),
         ("WGO? [<gen>]", "1 while running"), ("RTR <rate>", "servo cycles per record point"),
         ("RTR?", "record rate"), ("DRC <t> <source> <option>", "record table configuration"),
         ("DRC? [<t>]", "record table configuration"), ("TNR?", "number of record tables"),
         ("DRL? [<t>]", "points recorded"), ("DRR? <offset> <n> <t>...", "read recorded data"),
         ("STP", "stop all"), ("#24", "stop all"))


class GCSCommandError(Exception):
    """A command the controller refuses: ``code`` is the GCS error code it sets."""

    def __init__(self, code: int, message: str = ""):
        super().__init__(f"GCS error {code}: {message}")
        self.code = int(code)


def split_commands(buffer: str) -> tuple[list[str], str]:
    """Split received text into whole commands and the incomplete rest.

    A command ends with LF (a CR before it is dropped); a control character other than LF/CR
    at the start of a command (``chr(24)``: stop all) is a command by itself.

    Parameters
    ----------
    buffer : str
        Text received so far.

    Returns
    -------
    commands : list of str
        Complete commands, without their LF.
    rest : str
        The start of the next command.
    """
    out, i = [], 0
    while i < len(buffer):
        if buffer[i] not in "\r\n" and ord(buffer[i]) < 32:
            out.append(buffer[i])
            i += 1
            continue
        j = buffer.find("\n", i)
        if j < 0:
            break
        out.append(buffer[i:j].rstrip("\r"))
        i = j + 1
    return out, buffer[i:]


def _answer(lines) -> str:
    """GCS answer text: lines joined by ``" \\n"``, the last ended by ``"\\n"``."""
    return " \n".join(str(x) for x in lines) + "\n"


def _num(x) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(x))


def _int(tok: str) -> int:
    try:
        return int(tok)
    except ValueError:
        raise GCSCommandError(PARAM_SYNTAX, f"expected an integer, got {tok!r}") from None


def _float(tok: str) -> float:
    try:
        val = float(tok)
    except ValueError:
        raise GCSCommandError(PARAM_SYNTAX, f"expected a number, got {tok!r}") from None
    if not math.isfinite(val):
        raise GCSCommandError(PARAM_SYNTAX, f"expected a finite number, got {tok!r}")
    return val


def _pairs(args: list[str]) -> list[tuple[str, str]]:
    """``<id> <value>`` pairs of a set command (at least one)."""
    if not args or len(args) % 2:
        raise GCSCommandError(PARAM_SYNTAX, "expected <id> <value> pairs")
    return list(zip(args[0::2], args[1::2]))


class _Run:
    """One wave-generator run: the voltage it plays, its simulation and its clock.

    Parameters
    ----------
    played_V : numpy.ndarray
        The voltage commanded at each control period, V.
    Ts_s : float
        Control period, s.
    decimation : int
        Control periods per recorded point.
    recorded : dict
        Record table id -> ``"position"``/``"voltage"`` (the tables that record).
    capacity : int
        Points per record table.
    realtime : bool
    """

    def __init__(self, played_V, Ts_s, decimation, recorded, capacity, realtime):
        self.played_V, self.Ts_s, self.decimation = played_V, float(Ts_s), int(decimation)
        self.recorded, self.capacity, self.realtime = recorded, int(capacity), realtime
        self.n = len(played_V)
        self.start_s = time.monotonic()
        self.done = threading.Event()
        self.y_m = self.u_V = None
        self.failure = None
        self.stopped_at = None
        self.finished = False  # the controller has taken its end into account

    def simulate(self, fn) -> None:
        """Run ``fn() -> (y_m, u_V)``; a failure is kept in :attr:`failure`, never raised."""
        try:
            self.y_m, self.u_V = fn()
        except Exception as exc:  # noqa: BLE001 - a failed run is a GCS error, not a crash
            self.failure = f"{type(exc).__name__}: {exc}"
        finally:
            self.done.set()

    def played(self) -> int:
        """Control periods played so far."""
        if self.stopped_at is not None:
            return self.stopped_at
        if not self.realtime:
            return self.n if self.done.is_set() else 0
        return min(self.n, int((time.monotonic() - self.start_s) / self.Ts_s))

    def running(self) -> bool:
        """True until the run's time has passed and its simulation finished (or a stop)."""
        if self.stopped_at is not None:
            return False
        return not self.done.is_set() or self.played() < self.n

    def points(self) -> int:
        """Points in each recording table so far."""
        if self.failure is not None:
            return 0
        return min(self.capacity, -(-self.played() // self.decimation))

    def column(self, what: str) -> np.ndarray:
        """The recorded values of ``what`` (``"position"`` um, ``"voltage"`` V) so far."""
        self.done.wait()
        src = self.y_m * 1e6 if what == "position" else self.u_V
        return src[:self.played():self.decimation][:self.capacity]

    def last(self, what: str):
        """The last played value of ``what`` (None: nothing played or not simulated yet)."""
        k = self.played()
        if k == 0 or not self.done.is_set() or self.failure is not None:
            return None
        return float(self.y_m[k - 1] * 1e6 if what == "position" else self.u_V[k - 1])


def _trial_run(problem, host, overrides: dict, played_V: np.ndarray, seed: int):
    """The studio's simulation of one run: ``(y_m, u_V)``, each ``(n,)``.

    The call of :meth:`studio.learning.ilc._Trials.run` on a time grid of the run's length: for
    the problem's horizon its numbers are those of a simulated ILC trial (the table host ignores
    the reference row)."""
    from studio.simulate import reference_for_controller, simulate

    t_s = np.arange(len(played_V)) * problem.Ts_s
    rc = reference_for_controller(problem, host, t_s)
    res = simulate(problem, host, scenarios=[overrides], table_V=played_V[None], seed=seed,
                   t_s=t_s, r_ctrl=rc)
    res.require_finite("a run of the device simulator")
    return res.y_m[0], res.u_V[0]


class SimulatedController:
    """The GCS state machine of a PI controller driving the problem's simulated stage.

    Parameters
    ----------
    problem : studio.problem.Problem
    scenario : int
        Index into ``problem.scenarios()``: the plant the runs are simulated on.
    seed : int, optional
        Base of the runs' noise seeds (default: the problem's seed; see the module docstring).
    max_table_points : int, optional
        The longest wave table accepted (default the ``[device]`` section's).
    max_record_points : int, optional
        The record tables' capacity in points (default the ``[device]`` section's).
    realtime : bool
        Runs last their duration in wall time (see the module docstring).

    Attributes
    ----------
    commands : list of str
        Every command line received, in order.
    spec : studio.device.spec.DeviceSpec
    runs : int
        Runs started so far (the next run's noise is ``trial_seed(seed, runs)``).
    last_failure : str or None
        Why the last failed simulation failed (error 555).
    """

    def __init__(self, problem, *, scenario: int = 0, seed: int | None = None,
                 max_table_points: int | None = None, max_record_points: int | None = None,
                 realtime: bool = True):
        from studio.controllers.registry import with_table_feedforward
        from studio.simulate import control_context

        scenarios = problem.scenarios()
        if not 0 <= int(scenario) < len(scenarios):
            raise ValueError(f"scenario {scenario} out of range: the problem has "
                             f"{len(scenarios)} (0..{len(scenarios) - 1})")
        self.problem, self.scenario, self.spec = problem, int(scenario), problem.device_spec()
        self.overrides = scenarios[self.scenario]
        self.seed = int(problem.seed if seed is None else seed)
        self.max_table_points = int(max_table_points or self.spec.max_table_points)
        self.max_record_points = int(max_record_points or self.spec.max_record_points)
        self.realtime = bool(realtime)
        self.host = with_table_feedforward("ff", control_context(problem), None)
        self.commands: list[str] = []
        self.runs = 0
        self.last_failure = None
        self._error = 0
        self._table_V: list[float] = []
        self._gen = {"table": 0, "cycles": 0, "rate": 1, "interpol": 0, "offset_V": 0.0}
        self._record_rate = 1
        s = self.spec
        #: record table -> (source, option) (``DRC``)
        self._record_config = {t: (s.axis, 0) for t in range(1, self.n_record_tables + 1)}
        self._record_config[s.position_record_table] = (s.axis, s.position_record_option)
        self._record_config[s.voltage_record_table] = (str(s.output_channel),
                                                       s.voltage_record_option)
        self._sva_V = 0.0
        self._out_V = 0.0
        self._pos_um = 0.0
        self._run: _Run | None = None
        self._thread: threading.Thread | None = None

    @property
    def n_record_tables(self) -> int:
        """Record tables (``TNR?``)."""
        s = self.spec
        return max(s.position_record_table, s.voltage_record_table, MIN_RECORD_TABLES)

    def idn(self) -> str:
        """The ``*IDN?`` text."""
        from studio import __version__

        return (f"(c)2026 piezo-studio, E-517 simulator, {self.problem.name} scenario "
                f"{self.scenario}, {__version__}")

    # -- dispatch ------------------------------------------------------------------------------

    def handle(self, line: str) -> str | None:
        """Interpret one command line (without its LF).

        Parameters
        ----------
        line : str

        Returns
        -------
        str or None
            The answer with GCS line endings for a query (an empty line if the query failed),
            None for a set command.
        """
        self.commands.append(line)
        self._update()
        words = line.split()
        if not words:
            return None
        name, args = words[0], words[1:]
        query = name.endswith("?")
        method = _COMMANDS.get(name.upper())
        try:
            if method is None:
                raise GCSCommandError(UNKNOWN_COMMAND, f"unknown command {name!r}")
            answer = method(self, args)
        except GCSCommandError as exc:
            self._error = exc.code
            return "\n" if query else None
        except Exception as exc:  # noqa: BLE001 - a fault of the simulator, never a crash
            self.last_failure = f"{type(exc).__name__}: {exc}"
            self._error = UNKNOWN_ERROR
            return "\n" if query else None
        return answer if query else None

    def _update(self) -> None:
        """Take the end of a finished run into account (output, position, a failure)."""
        run = self._run
        if run is None or run.finished or run.running() or not run.done.is_set():
            return  # a stopped run's simulation may still be finishing: taken at a later call
        run.finished = True
        if run.failure is not None:
            self.last_failure = run.failure
            self._error = UNKNOWN_ERROR
            return
        for what in ("voltage", "position"):
            val = run.last(what)
            if val is not None:
                if what == "voltage":
                    self._out_V = val
                else:
                    self._pos_um = val

    def _running(self) -> bool:
        return self._run is not None and self._run.running()

    def _refuse_if_running(self) -> None:
        if self._running():
            raise GCSCommandError(WAVE_GENERATOR_ACTIVE, "the wave generator is running")

    # -- ids ------------------------------------------------------------------------------------

    def _axes(self, args) -> list[str]:
        for a in args:
            if a != self.spec.axis:
                raise GCSCommandError(INVALID_AXIS, f"no axis {a!r}")
        return list(args) or [self.spec.axis]

    def _check_gen(self, tok: str) -> int:
        g = _int(tok)
        if g != self.spec.wave_generator:
            raise GCSCommandError(WAV_INDEX_ERROR, f"no wave generator {g}")
        return g

    def _gens(self, args) -> list[int]:
        return [self._check_gen(a) for a in args] or [self.spec.wave_generator]

    def _check_wave_table(self, tok: str) -> int:
        t = _int(tok)
        if t != self.spec.wave_table:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, f"no wave table {t}")
        return t

    def _check_record_table(self, tok: str) -> int:
        t = _int(tok)
        if not 1 <= t <= self.n_record_tables:
            raise GCSCommandError(INVALID_RECORDER_TABLE, f"no record table {t}")
        return t

    def _record_tables(self, args) -> list[int]:
        return [self._check_record_table(a) for a in args] or list(self._record_config)

    def _gen_query(self, args, value) -> str:
        return _answer(f"{g}={value}" for g in self._gens(args))

    # -- identification and errors -------------------------------------------------------------

    def _idn_q(self, args):
        return _answer([self.idn()])

    def _csv_q(self, args):
        return _answer(["2.0"])

    def _err_q(self, args):
        code, self._error = self._error, 0
        return _answer([code])

    def _hlp_q(self, args):
        return _answer(["The following commands are available:"]
                       + [f"{c} - {what}" for c, what in _HELP] + ["end of help"])

    def _sai_q(self, args):
        return _answer([self.spec.axis])

    # -- servo and open-loop output ------------------------------------------------------------

    def _svo(self, args):
        pairs = _pairs(args)
        self._axes([a for a, _ in pairs])
        for _, v in pairs:
            if _int(v) not in (0, 1):
                raise GCSCommandError(PARAM_OUT_OF_RANGE, "SVO takes 0 or 1")
            if _int(v) == 1:
                raise GCSCommandError(CMD_NOT_ALLOWED_FOR_STAGE,
                                      "the simulated stage has no closed loop")

    def _svo_q(self, args):
        return _answer(f"{a}=0" for a in self._axes(args))

    def _sva(self, args):
        pairs = _pairs(args)
        self._axes([a for a, _ in pairs])
        vals = [_float(v) for _, v in pairs]
        for v in vals:
            if not self.spec.u_min_V <= v <= self.spec.u_max_V:
                raise GCSCommandError(VOLTAGE_OUT_OF_LIMITS, f"{v!r} V out of the range")
        self._refuse_if_running()
        self._sva_V = self._out_V = vals[-1]

    def _sva_q(self, args):
        return _answer(f"{a}={_num(self._sva_V)}" for a in self._axes(args))

    def _vol_q(self, args):
        chans = [_int(a) for a in args] or [self.spec.output_channel]
        if any(c != self.spec.output_channel for c in chans):
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "no such output channel")
        val = self._run.last("voltage") if self._running() else None
        return _answer(f"{c}={_num(self._out_V if val is None else val)}" for c in chans)

    def _pos_q(self, args):
        axes = self._axes(args)
        val = self._run.last("position") if self._running() else None
        return _answer(f"{a}={_num(self._pos_um if val is None else val)}" for a in axes)

    # -- wave table -----------------------------------------------------------------------------

    def _wav(self, args):
        if len(args) < 5:
            raise GCSCommandError(PARAM_SYNTAX, "WAV <table> X|& PNT <first> <n> <values>")
        self._check_wave_table(args[0])
        mode, kind = args[1].upper(), args[2].upper()
        if mode not in ("X", "&"):
            raise GCSCommandError(PARAM_SYNTAX, "WAV takes X (new table) or & (append)")
        if kind != "PNT":
            raise GCSCommandError(WAV_TYPE_NOT_SUPPORTED, f"wave type {args[2]!r}")
        first, n = _int(args[3]), _int(args[4])
        values = [_float(v) for v in args[5:]]
        if n != len(values):
            raise GCSCommandError(PARAM_NR, f"{n} points announced, {len(values)} sent")
        if n < 1:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "no points")
        if self._running() and self._gen["table"] == self.spec.wave_table:
            raise GCSCommandError(WAVE_GENERATOR_ACTIVE, "the table is being played")
        old = [] if mode == "X" else self._table_V
        if first != len(old) + 1:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, f"the first point must be {len(old) + 1}")
        if len(old) + n > self.max_table_points:
            raise GCSCommandError(WAVE_TOO_LARGE, f"more than {self.max_table_points} points")
        self._table_V = old + values

    def _wms_q(self, args):
        tables = [self._check_wave_table(a) for a in args] or [self.spec.wave_table]
        return _answer(f"{t}={self.max_table_points}" for t in tables)

    # -- wave generator -------------------------------------------------------------------------

    def _set_gen(self, args, key, parse) -> None:
        """A ``<gen> <value>`` set command of the generator."""
        pairs = _pairs(args)
        vals = [(self._check_gen(g), parse(v)) for g, v in pairs]
        self._refuse_if_running()
        self._gen[key] = vals[-1][1]

    def _wsl(self, args):
        def table(tok):
            return 0 if _int(tok) == 0 else self._check_wave_table(tok)
        self._set_gen(args, "table", table)

    def _wsl_q(self, args):
        return self._gen_query(args, self._gen["table"])

    def _wgc(self, args):
        def cycles(tok):
            c = _int(tok)
            if c < 0:
                raise GCSCommandError(PARAM_OUT_OF_RANGE, "cycles must be >= 0")
            return c
        self._set_gen(args, "cycles", cycles)

    def _wgc_q(self, args):
        return self._gen_query(args, self._gen["cycles"])

    def _wtr(self, args):
        if not args or len(args) % 3:
            raise GCSCommandError(PARAM_SYNTAX, "WTR <gen> <rate> <interpolation>")
        triples = [(self._check_gen(g), _int(r), _int(i))
                   for g, r, i in zip(args[0::3], args[1::3], args[2::3])]
        for _, rate, interpol in triples:
            if rate < 1 or interpol != 0:
                raise GCSCommandError(PARAM_OUT_OF_RANGE, "rate >= 1, interpolation 0")
        self._refuse_if_running()
        self._gen["rate"], self._gen["interpol"] = triples[-1][1:]

    def _wtr_q(self, args):
        return self._gen_query(args, f"{self._gen['rate']} {self._gen['interpol']}")

    def _wos(self, args):
        self._set_gen(args, "offset_V", _float)

    def _wos_q(self, args):
        return self._gen_query(args, _num(self._gen["offset_V"]))

    def _wgo(self, args):
        pairs = [(self._check_gen(g), _int(m)) for g, m in _pairs(args)]
        mode = pairs[-1][1]
        if mode not in (0, 1):
            raise GCSCommandError(WGO_BIT_NOT_SUPPORTED, f"mode {mode}: only 0 and 1")
        if mode == 0:
            self._stop()
        else:
            self._start()

    def _wgo_q(self, args):
        return self._gen_query(args, int(self._running()))

    def _start(self) -> None:
        """Validate the generator's settings and start a run (see the module docstring)."""
        self._refuse_if_running()
        decimation = self._check_start()
        played = np.tile(np.asarray(self._table_V, float) + self._gen["offset_V"],
                         self._gen["cycles"])
        recorded = {t: ("position" if opt == self.spec.position_record_option else "voltage")
                    for t, (_, opt) in self._record_config.items() if opt != 0}
        if self._thread is not None:
            self._thread.join()  # a stopped run's simulation: one at a time
        from studio.learning.ilc import trial_seed

        seed = trial_seed(self.seed, self.runs)
        self.runs += 1
        run = _Run(played, self.problem.Ts_s, decimation, recorded, self.max_record_points,
                   self.realtime)
        self._run = run

        def work():
            return _trial_run(self.problem, self.host, self.overrides, played, seed)

        # in the background: the client's ERR? after WGO is answered at once, however long
        # the simulation takes (PIPython waits a few seconds for an answer)
        self._thread = threading.Thread(target=run.simulate, args=(work,), daemon=True,
                                        name="device-simulator-run")
        self._thread.start()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the end of the present run (its simulation and, in realtime, its duration).

        Parameters
        ----------
        timeout_s : float, optional
            Longest wait, s (None: no limit).

        Returns
        -------
        bool
            True if no run is going on any more.
        """
        run = self._run
        if run is None:
            return True
        if not run.done.wait(timeout_s):
            return False
        if run.realtime and run.stopped_at is None:
            left_s = run.start_s + run.n * run.Ts_s - time.monotonic()
            if timeout_s is not None and left_s > timeout_s:
                return False
            time.sleep(max(0.0, left_s))
        return True

    def _check_start(self) -> int:
        """The error a start would raise, or the record decimation (periods per point)."""
        g = self._gen
        if g["table"] == 0:
            raise GCSCommandError(NO_WAVE_SELECTED, "no wave table connected (WSL)")
        if not self._table_V:
            raise GCSCommandError(WAV_NOT_DEFINED, "the wave table is empty")
        if g["cycles"] < 1:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "WGC cycles must be >= 1 (no endless run)")
        period_s = g["rate"] * self.spec.servo_cycle_s
        if abs(period_s - self.problem.Ts_s) > 1e-9 * self.problem.Ts_s:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, f"WTR rate {g['rate']} gives a period of "
                                  f"{period_s:g} s, the simulated loop runs at "
                                  f"{self.problem.Ts_s:g} s")
        if self._record_rate % g["rate"]:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "RTR rate must be a multiple of WTR's")
        return self._record_rate // g["rate"]

    def _stop(self) -> None:
        """Stop a run: the record keeps the points played so far."""
        run = self._run
        if run is not None and run.running():
            run.stopped_at = run.played()
        self._update()

    def _stp(self, args):
        if args:
            raise GCSCommandError(PARAM_SYNTAX, "STP takes no argument")
        self._stop()
        raise GCSCommandError(STOP, "stopped by command")

    def _stp_all(self, args):
        self._stp(args)

    # -- data recorder --------------------------------------------------------------------------

    def _rtr(self, args):
        if len(args) != 1:
            raise GCSCommandError(PARAM_SYNTAX, "RTR <rate>")
        rate = _int(args[0])
        if rate < 1:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "rate must be >= 1")
        self._refuse_if_running()
        self._record_rate = rate

    def _rtr_q(self, args):
        return _answer([self._record_rate])

    def _drc(self, args):
        if not args or len(args) % 3:
            raise GCSCommandError(PARAM_SYNTAX, "DRC <table> <source> <option>")
        s = self.spec
        sources = {s.position_record_option: s.axis,
                   s.voltage_record_option: str(s.output_channel)}
        new = {}
        for t, src, opt in zip(args[0::3], args[1::3], args[2::3]):
            t, opt = self._check_record_table(t), _int(opt)
            if opt != 0 and opt not in sources:
                raise GCSCommandError(INVALID_RECORDER_OPTION, f"option {opt}")
            if opt != 0 and src != sources[opt]:
                raise GCSCommandError(INVALID_RECORDER_SOURCE, f"source {src!r}")
            new[t] = (src, opt)
        self._refuse_if_running()
        self._record_config.update(new)

    def _drc_q(self, args):
        return _answer(f"{t}={self._record_config[t][0]} {self._record_config[t][1]}"
                       for t in self._record_tables(args))

    def _tnr_q(self, args):
        return _answer([self.n_record_tables])

    def _points(self, table: int) -> int:
        run = self._run
        if run is None or table not in run.recorded:
            return 0
        return run.points()

    def _drl_q(self, args):
        return _answer(f"{t}={self._points(t)}" for t in self._record_tables(args))

    def _drr_q(self, args):
        if len(args) < 3:
            raise GCSCommandError(PARAM_SYNTAX, "DRR? <offset> <n> <table> ...")
        first, n = _int(args[0]), _int(args[1])
        tables = [self._check_record_table(t) for t in args[2:]]
        if first < 1 or n < 1:
            raise GCSCommandError(PARAM_OUT_OF_RANGE, "offset and n must be >= 1")
        for t in tables:
            if first - 1 + n > self._points(t):
                raise GCSCommandError(NOT_ENOUGH_RECORDED_DATA, f"table {t} holds "
                                      f"{self._points(t)} points")
        cols = [self._run.column(self._run.recorded[t])[first - 1:first - 1 + n] for t in tables]
        return self._gcs_array(tables, cols, n)

    def _gcs_array(self, tables, cols, n) -> str:
        """A GCS array answer: header, then one line of values per point."""
        s = self.spec
        names = {"position": f"Real position of axis {s.axis}",
                 "voltage": f"Voltage of output channel {s.output_channel}"}
        dt = self._run.Ts_s * self._run.decimation
        dt_text = f"{dt:.6e}" if float(f"{dt:.6e}") == dt else repr(dt)
        head = ["# REM piezo-studio device simulator", "# VERSION = 1", "# TYPE = 1",
                "# SEPARATOR = 32", f"# DIM = {len(tables)}", f"# SAMPLE_TIME = {dt_text}",
                f"# NDATA = {n}"]
        head += [f"# NAME{i} = {names[self._run.recorded[t]]}" for i, t in enumerate(tables)]
        head.append("# END_HEADER")
        rows = (" ".join(repr(float(c[k])) for c in cols) for k in range(n))
        return _answer(head + list(rows))


_COMMANDS = {
    "*IDN?": SimulatedController._idn_q, "CSV?": SimulatedController._csv_q,
    "ERR?": SimulatedController._err_q, "HLP?": SimulatedController._hlp_q,
    "SAI?": SimulatedController._sai_q, "SVO": SimulatedController._svo,
    "SVO?": SimulatedController._svo_q, "SVA": SimulatedController._sva,
    "SVA?": SimulatedController._sva_q, "VOL?": SimulatedController._vol_q,
    "POS?": SimulatedController._pos_q, "WAV": SimulatedController._wav,
    "WMS?": SimulatedController._wms_q, "WSL": SimulatedController._wsl,
    "WSL?": SimulatedController._wsl_q, "WGC": SimulatedController._wgc,
    "WGC?": SimulatedController._wgc_q, "WTR": SimulatedController._wtr,
    "WTR?": SimulatedController._wtr_q, "WOS": SimulatedController._wos,
    "WOS?": SimulatedController._wos_q, "WGO": SimulatedController._wgo,
    "WGO?": SimulatedController._wgo_q, "RTR": SimulatedController._rtr,
    "RTR?": SimulatedController._rtr_q, "DRC": SimulatedController._drc,
    "DRC?": SimulatedController._drc_q, "TNR?": SimulatedController._tnr_q,
    "DRL?": SimulatedController._drl_q, "DRR?": SimulatedController._drr_q,
    "STP": SimulatedController._stp, "#24": SimulatedController._stp_all,
    STOP_ALL: SimulatedController._stp_all,
}
