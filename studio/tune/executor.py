"""Executors for scenario sets: in-process vectorised (default) or a Dask cluster.

A Monte Carlo robustness study can outgrow one machine; the executors split the scenarios into
chunks, and each chunk is one mapped CasADi simulation.  Workers rebuild the controller from its
name, options and parameters (CasADi objects are not shipped over the network), so a cluster
gets exactly the same numbers as the local process.
"""

from __future__ import annotations

import numpy as np

from studio.errors import StudioError
from studio.simulate import IOChain, simulate


def _metrics_chunk(problem, controller_spec, scenarios: list[dict], table_V=None) -> dict:
    """Simulate one chunk of scenarios; ``controller_spec = (name, params, options)`` or a
    Controller instance; ``table_V`` (V, ``(N,)``) the voltage table of a controller with one
    (its spec is then that of :func:`studio.controllers.registry.with_table_feedforward`)."""
    if isinstance(controller_spec, tuple):
        from studio.controllers.registry import build_controller, with_table_feedforward

        name, params, options = controller_spec
        if table_V is None:
            controller = build_controller(problem, name, params, **options)
        else:
            from studio.simulate import control_context

            controller = with_table_feedforward(name, control_context(problem), params,
                                                **options)
    else:
        controller = controller_spec
    if table_V is None:
        res = simulate(problem, controller, scenarios=scenarios, quantize="exact", states=False)
    else:
        res = simulate(problem, controller, scenarios=scenarios, quantize="exact",
                       table_V=table_V, states=False)
    return run_metrics(problem, res)


def run_metrics(problem, res) -> dict:
    """The evaluation's metrics of a simulated run ``res`` (every scenario, scenario 0 nominal):
    ``rms_m`` and ``pp_m`` of ``r - x`` per scenario (m), ``u_min_V``, ``u_max_V`` and the
    nominal ``saturation_fraction`` (samples within a DAC step of a voltage limit)."""
    e = res.r_m[None, :] - res.x_m
    io = IOChain.from_problem(problem)
    u = res.u_V
    lo, hi = io.u_min_V, io.u_max_V
    tol = 1e-9 + (problem.actuator.dac_lsb_V * problem.actuator.amplifier_gain
                  if not problem.actuator.ideal else 0.0)
    sat = np.mean((u[0] <= lo + tol) | (u[0] >= hi - tol)) if lo is not None else 0.0
    return {"rms_m": np.sqrt(np.mean(e ** 2, axis=1)).tolist(),
            "pp_m": (e.max(axis=1) - e.min(axis=1)).tolist(),
            "u_min_V": float(u.min()), "u_max_V": float(u.max()),
            "saturation_fraction": float(sat)}


def _merge(parts: list[dict]) -> dict:
    out = {"rms_m": [], "pp_m": []}
    for p in parts:
        out["rms_m"] += p["rms_m"]
        out["pp_m"] += p["pp_m"]
    out["u_min_V"] = min(p["u_min_V"] for p in parts)
    out["u_max_V"] = max(p["u_max_V"] for p in parts)
    out["saturation_fraction"] = parts[0]["saturation_fraction"]  # chunk 0 holds the nominal
    return out


class InProcessExecutor:
    """Every scenario in one vectorised CasADi call in this process."""

    def evaluate(self, problem, controller, scenarios: list[dict], table_V=None) -> dict:
        if table_V is None:
            return _metrics_chunk(problem, controller, scenarios)
        return _metrics_chunk(problem, controller, scenarios, table_V)


#: how long to wait for a Dask scheduler to answer, s
CONNECT_TIMEOUT_S = 10.0


class DaskExecutor:
    """Scenario chunks on a ``dask.distributed`` cluster.

    Parameters
    ----------
    workers : int, optional
        Start a local cluster (processes on this machine, loopback only) with this many workers.
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``) instead.
    chunk : int
        Scenarios per task.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, chunk: int = 8):
        self.workers = workers
        self.scheduler = scheduler
        self.chunk = chunk
        self._client = None
        self._cluster = None

    def _connect(self):
        if self._client is None:
            from dask.distributed import Client, LocalCluster

            if self.scheduler:
                try:
                    self._client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
                except (OSError, TimeoutError, ValueError) as exc:
                    reason = str(exc).split("\n")[0]
                    raise StudioError(f"cannot reach the Dask scheduler within "
                                      f"{CONNECT_TIMEOUT_S:g} s ({reason}); check the address "
                                      "(tcp://HOST:PORT) and that the scheduler runs",
                                      where=f"--scheduler {self.scheduler}") from None
            else:
                self._cluster = LocalCluster(n_workers=self.workers or 2, threads_per_worker=1,
                                             host="127.0.0.1", dashboard_address=None,
                                             processes=True)
                self._client = Client(self._cluster)
        return self._client

    def evaluate(self, problem, controller, scenarios: list[dict], table_V=None) -> dict:
        """Metrics of ``controller`` over ``scenarios``; ``table_V`` (V) its voltage table, when
        it has one (it is rebuilt by its base name, :attr:`table_base`, on the workers)."""
        client = self._connect()
        name = controller.name if table_V is None else controller.table_base
        spec = (name, dict(controller.params), getattr(controller, "options", {}))
        chunks = [scenarios[i:i + self.chunk] for i in range(0, len(scenarios), self.chunk)]
        extra = () if table_V is None else (np.asarray(table_V, float),)
        futures = [client.submit(_metrics_chunk, problem, spec, c, *extra, pure=False)
                   for c in chunks]
        return _merge(client.gather(futures))

    def close(self):
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None


def make_executor(workers: int | None = None, scheduler: str | None = None):
    """In-process unless ``workers`` or ``scheduler`` is given.  A scheduler is connected to
    here, before any work, so an unreachable address fails fast (:class:`StudioError`)."""
    if workers is not None and workers < 1:
        raise StudioError(f"need at least one worker, got {workers}", where="--workers")
    if workers or scheduler:
        executor = DaskExecutor(workers=workers, scheduler=scheduler)
        if scheduler:
            executor._connect()
        return executor
    return InProcessExecutor()
