"""Options and helpers shared by the commands."""

from __future__ import annotations


DEFAULT_PROBLEM = "problems/thesis.toml"


def add_problem(p, required: bool = False):
    p.add_argument("--problem", "-p", default=None if required else DEFAULT_PROBLEM,
                   required=required, metavar="FILE",
                   help=f"problem file (TOML){'' if required else f'; default {DEFAULT_PROBLEM}'}")


def add_json(p):
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def add_force(p):
    p.add_argument("--force", action="store_true", help="overwrite existing output")


def load(args):
    from studio.problem import load_problem

    return load_problem(args.problem)


# -- value types of options: a wrong value is refused by the parser, before any work ----------

def _parse_number(text: str, integer: bool):
    import argparse
    import math

    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None
    if not integer and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def number_type(*, integer: bool = False, at_least=None, above=None, at_most=None,
                unit: str = "", limit_name: str = ""):
    """An argparse ``type`` for a number with bounds (``at_least``/``at_most`` inclusive,
    ``above`` exclusive); ``unit`` and ``limit_name`` go into the message."""
    import argparse

    u = f" {unit}" if unit else ""

    def parse(text: str):
        value = _parse_number(text, integer)
        if at_least is not None and value < at_least:
            raise argparse.ArgumentTypeError(f"must be >= {at_least:g}{u}, got {text}")
        if above is not None and not value > above:
            raise argparse.ArgumentTypeError(f"must be > {above:g}{u}, got {text}")
        if at_most is not None and value > at_most:
            what = f" (the studio's limit {limit_name})" if limit_name else ""
            raise argparse.ArgumentTypeError(f"must be <= {at_most:g}{u}{what}, got {text}")
        return value

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in messages
    return parse


def count_type(most: int, limit_name: str):
    """Counts (steps, scenarios, workers): integers from 1 up to ``most``, the limit of
    :mod:`studio.limits` called ``limit_name``."""
    return number_type(integer=True, at_least=1, at_most=most, limit_name=limit_name)


def seed_type():
    """Seeds: integers >= 0 (numpy's generators refuse negative ones)."""
    return number_type(integer=True, at_least=0, at_most=2 ** 63 - 1)


def iterations_type():
    """Iteration counts: integers >= 1 up to :data:`studio.limits.MAX_ITERATIONS`."""
    from studio.limits import MAX_ITERATIONS

    return number_type(integer=True, at_least=1, at_most=MAX_ITERATIONS,
                       limit_name="MAX_ITERATIONS")


def filter_order_type():
    """IMC filter orders: integers from 1 up to :data:`studio.limits.MAX_FILTER_ORDER` (the
    controllers refuse orders below the plant's relative degree with their own message)."""
    from studio.limits import MAX_FILTER_ORDER

    return number_type(integer=True, at_least=1, at_most=MAX_FILTER_ORDER,
                       limit_name="MAX_FILTER_ORDER")


def duration_type():
    """Durations in s: finite and > 0."""
    return number_type(above=0.0, unit="s")
