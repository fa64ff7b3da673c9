"""What a parameters file records of a tuned repetitive controller (``rc``), read generically.

:func:`studio.controllers.repetitive.tune_rc` returns a
:class:`~studio.controllers.repetitive.RepetitiveController` built around a base controller
*object*; a parameters file, a Dask worker and the design flow rebuild it from JSON with
:func:`studio.controllers.registry.build_controller`.  This module reads that JSON off the tuned
controller without knowing the class's internals:

- :func:`recorded_options`: every constructor keyword the class declares in its
  ``option_domains`` that the object exposes as an attribute of the same name (``period_s``,
  ``lead_samples``, ``q_sections``, and whatever the class declares later), what the tuner's
  dict returns for them, the base as its registry name (``base``) and the base's own structural
  options (``base_options``, when it has any);
- :func:`same_step`: a rebuilt controller's step against the tuned one's, bit for bit on random
  inputs, so a structural option the class does not expose is caught when the file is written,
  not when it is read.
"""

from __future__ import annotations

import numpy as np

from studio.controllers.domains import option_problem
from studio.controllers.registry import (RC_BASE_KEY, RC_BASE_OPTIONS_KEY, option_domains,
                                         registry_name)
from studio.errors import DesignError

__all__ = ["recorded_options", "same_step"]


def _as_plain(value):
    """``value`` as a JSON scalar (a numpy scalar as its Python value); None if it is none."""
    if isinstance(value, np.generic):
        value = value.item()
    return value if isinstance(value, (str, bool, int, float)) else None


def own_options(controller) -> dict:
    """The structural options ``controller`` exposes as plain values: its ``options`` (as the
    registry records them), then each keyword of its class's ``option_domains`` that it holds
    as an attribute."""
    out = {}
    for key, value in (getattr(controller, "options", None) or {}).items():
        if _as_plain(value) is not None:
            out[key] = _as_plain(value)
    for key in getattr(type(controller), "option_domains", {}):
        if key not in out and _as_plain(getattr(controller, key, None)) is not None:
            out[key] = _as_plain(getattr(controller, key))
    return out


def recorded_options(controller, tuned: dict | None = None) -> dict:
    """The options that rebuild the repetitive controller ``controller`` (JSON values).

    Parameters
    ----------
    controller : studio.controllers.repetitive.RepetitiveController
        The tuned controller.
    tuned : dict, optional
        What the tuner returned (:func:`~studio.controllers.repetitive.tune_rc`); its entries
        named like a declared option (``lead_samples``, ``q_sections``, ...) fill in what the
        object does not expose.  Other keys are ignored, so the tuner may return more.

    Returns
    -------
    dict
        The class's declared options the object exposes (``period_s`` in s, ``lead_samples``,
        ``q_sections``, ...), ``base`` (registry name) and, if the base has structural options,
        ``base_options``.

    Raises
    ------
    DesignError
        An option value outside its declared domain, or a base that is not registered.
    """
    declared = getattr(type(controller), "option_domains", {})
    domains = {**option_domains("rc"), **declared}
    out = {k: v for k, v in own_options(controller).items() if k in declared}
    for key in declared:
        # the object is the truth; the tuner's dict may report a same-named figure that is not
        # the option (its q_cutoff_Hz is the filter's half-power frequency, say)
        if key not in out and tuned and _as_plain(tuned.get(key)) is not None:
            out[key] = _as_plain(tuned[key])
    base = getattr(controller, "base", None)
    if base is not None:
        out[RC_BASE_KEY] = registry_name(base)
        base_opts = own_options(base)
        if base_opts:
            out[RC_BASE_OPTIONS_KEY] = base_opts
    for key, value in out.items():
        problem = option_problem(domains[key], value)
        if problem is not None:
            raise DesignError(f"rc: the tuned option {key} cannot be recorded: {problem}")
    return out


def same_step(a, b, n_trials: int = 3, seed: int = 0) -> bool:
    """Whether controllers ``a`` and ``b`` have the same state size, parameters, initial state
    and step (bit for bit on ``n_trials`` random states and inputs of micrometres)."""
    if a.param_names != b.param_names or a.n_state != b.n_state:
        return False
    if not np.array_equal(a.param_vector(), b.param_vector()):
        return False
    if not np.array_equal(np.asarray(a.init(), float), np.asarray(b.init(), float)):
        return False
    rng = np.random.default_rng(seed)
    fa, fb, p = a.function(), b.function(), a.param_vector()
    for _ in range(n_trials):
        x = 1e-6 * rng.standard_normal(a.n_state)
        r = 1e-6 * rng.standard_normal(a.n_reference)
        y = 1e-6 * rng.standard_normal()
        ua, xa = fa(x, r, y, p)
        ub, xb = fb(x, r, y, p)
        if not (np.array_equal(np.array(ua), np.array(ub))
                and np.array_equal(np.array(xa), np.array(xb))):
            return False
    return True
