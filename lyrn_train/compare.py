"""Paired comparison of two closed-loop evaluations on the same trajectories (``lyrn evaluate compare``):
each file's GSS with its Wilson 95 % interval, the paired difference B - A in points, the trajectories
only one of them won, and McNemar's exact test on those (``lyrn_train.stats``). Trajectories are paired by
their index; only indices present in both files count."""

from __future__ import annotations

import json
from pathlib import Path

import click

from lyrn_runtime.atomic import atomic_write_text
from lyrn_train.stats import mcnemar, wilson_interval


def _outcomes(path: str) -> dict[int, bool]:
    try:
        d = json.loads(Path(path).read_text())
        return {int(t["index"]): bool(t["success"]) for t in d["trajectories"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise click.ClickException(f"{path} is not a 'lyrn evaluate closed-loop' JSON file: {e}") from None


def compare(a_path: str, b_path: str) -> dict:
    """The paired comparison of evaluation files A and B (JSON-ready)."""
    a, b = _outcomes(a_path), _outcomes(b_path)
    common = sorted(set(a) & set(b))
    if not common:
        raise click.ClickException(f"{a_path} and {b_path} share no trajectory index")
    xa, xb = [a[i] for i in common], [b[i] for i in common]
    c = mcnemar(xa, xb)
    return {
        "a": a_path, "b": b_path, "paired_trajectories": len(common),
        "a_GSS_percent": 100.0 * c.a_successes / c.n, "a_GSS_ci95": wilson_interval(c.a_successes, c.n),
        "b_GSS_percent": 100.0 * c.b_successes / c.n, "b_GSS_ci95": wilson_interval(c.b_successes, c.n),
        "difference_points": c.difference_points, "a_only": [i for i in common if a[i] and not b[i]],
        "b_only": [i for i in common if b[i] and not a[i]], "mcnemar_p": c.p_value,
    }


@click.command("compare")
@click.argument("a", type=click.Path(exists=True, dir_okay=False))
@click.argument("b", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the comparison here.")
def compare_cmd(a, b, json_path):
    """Paired comparison of two closed-loop evaluation files A and B (McNemar's exact test)."""
    r = compare(a, b)
    for k in ("a", "b"):
        lo, hi = r[f"{k}_GSS_ci95"]
        click.echo(f"{k.upper()}: {r[k]}: GSS {r[f'{k}_GSS_percent']:.1f} % (95 % CI {lo:.1f}-{hi:.1f})")
    click.echo(f"B - A: {r['difference_points']:+.1f} points on {r['paired_trajectories']} paired "
               f"trajectories; only A: {r['a_only']}, only B: {r['b_only']}; "
               f"McNemar exact p = {r['mcnemar_p']:.3g}")
    if json_path:
        atomic_write_text(json_path, json.dumps(r, indent=2) + "\n")
