"""The memory of a generated C module whose state is long (a repetitive controller's delay line).

The generated step (:mod:`studio.codegen.export`) keeps the whole controller state in the
caller's ``<prefix>_state`` struct, its initial value in a ``static const`` array (read-only
memory), and computes the next state into an array on the stack before accepting it.  For most
controllers these are a few dozen values; a repetitive controller holds one reference period
(``N + L`` samples) in its state, so each of the three is as long as the period memory.
:func:`module_memory` states them in bytes, beside the controller's own report
(:func:`studio.controllers.repetitive.memory_report`: the period memory against the C6713's L2
RAM and an STM32F407's SRAM).
"""

from __future__ import annotations

__all__ = ["BYTES_PER_VALUE", "module_memory"]

#: bytes of one stored value per precision of the module
BYTES_PER_VALUE = {"float": 4, "double": 8}


def module_memory(controller, precision: str) -> dict | None:
    """The memory of ``controller``'s generated module, or None for a controller without a
    memory report (every controller but ``rc``).

    Parameters
    ----------
    controller : studio.controllers.base.Controller
        The exported controller.
    precision : {"float", "double"}
        The module's arithmetic.

    Returns
    -------
    dict or None
        The controller's ``memory_report`` (its period memory in 4-byte floats against two
        targets' RAM) and the module's own arrays for ``precision``: ``c_state_bytes`` (the
        state in ``<prefix>_state``, caller-owned RAM), ``c_initial_state_bytes`` (the
        ``static const`` initial state), ``c_step_stack_bytes`` (the next state computed on the
        stack by every step), ``c_bytes_per_value``, ``c_total_bytes`` (the three together) and
        its fractions of the two targets' RAM, ``c_c6713_l2_fraction`` and
        ``c_stm32f407_sram_fraction``.
    """
    if getattr(controller, "name", None) != "rc":
        return None
    from studio.controllers.repetitive import memory_report

    size = BYTES_PER_VALUE[precision]
    n = int(controller.n_state)
    out = dict(memory_report(controller))
    total = 3 * n * size
    out.update({"c_bytes_per_value": size, "c_state_bytes": n * size,
                "c_initial_state_bytes": n * size, "c_step_stack_bytes": n * size,
                "c_total_bytes": total,
                "c_c6713_l2_fraction": total / out["c6713_l2_bytes"],
                "c_stm32f407_sram_fraction": total / out["stm32f407_sram_bytes"]})
    return out
