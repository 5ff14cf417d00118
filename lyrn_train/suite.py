"""``lyrn evaluate suite``: the shift suite (``lyrn_train.shifts``) for one or more models, and its table.

Each (shift, model) pair is one ``lyrn evaluate closed-loop --shift NAME --limit N`` run, written to
``<out>/<model name>/<protocol>-<shift>-<N>.json`` (+ ``.md``) and resumed from that file, or else from
the same shift's file of the longest other limit, when it exists (``closed_loop.resume_mismatches``: an
interrupted suite, or a longer ``--limit``, runs only what is missing; a file of another model or
setting is refused). ``<out>/suite.md`` and ``suite.json`` then hold one row per shift: each model's grasp
success with its Wilson interval, the shift's target, and every other model paired against the first (the
baseline) on the same trajectories (McNemar's exact test).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import click

from lyrn_runtime.atomic import atomic_write_text
from lyrn_runtime.model_meta import content_sha256
from lyrn_train.closed_loop import _resume_from, evaluate_closed_loop, resume_mismatches, same_trajectory
from lyrn_train.executor import executor_from_options, executor_options
from lyrn_train.protocols import PROTOCOLS
from lyrn_train.report import markdown_table
from lyrn_train.shifts import SHIFTS, get_shift
from lyrn_train.stats import mcnemar, wilson_interval

#: grasp-success target of each shift, percent (empty: no motion in every scene); the others: TARGET_DEFAULT
TARGETS = {"empty": 100.0}
TARGET_DEFAULT = 90.0


@dataclass(frozen=True)
class SuiteConfig:
    protocol: str = "table3"  # the protocol shape every shift is applied to (table3 or dynamic)
    shifts: tuple = tuple(SHIFTS)  # shift names, in table order
    limit: int = 80  # trajectories per shift (the first N: balanced over mug counts)

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol {self.protocol!r}: not one of {sorted(PROTOCOLS)}")
        for s in self.shifts:
            get_shift(s)  # its message lists the shifts
        if not self.shifts:
            raise ValueError("shifts: at least one")
        if self.limit < 1:
            raise ValueError(f"limit must be >= 1 trajectory, got {self.limit}")

    def path(self, out: Path, model_name: str, shift: str, limit: int | None = None) -> Path:
        n = self.limit if limit is None else limit
        return Path(out) / model_name / f"{self.protocol}-{shift}-{n}.json"

    def resume_path(self, out: Path, model_name: str, shift: str) -> Path:
        """This limit's file if it exists, else the same shift's file of the longest other limit, else
        this limit's (absent) file."""
        own = self.path(out, model_name, shift)
        if own.is_file():
            return own
        limits = []
        for f in own.parent.glob(f"{self.protocol}-{shift}-*.json"):
            tail = f.stem[len(f"{self.protocol}-{shift}-"):]
            if tail.isdigit():
                limits.append(int(tail))
        return self.path(out, model_name, shift, max(limits)) if limits else own


def parse_models(items) -> dict[str, str]:
    """``["new=runs/a/model.onnx", "exports/lyrn-edge.onnx"]`` -> ``{"new": ..., "lyrn-edge": ...}``, in order
    (the first is the baseline of the paired columns)."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, path = str(item).partition("=")
        if not sep or "/" in name or Path(str(item)).is_file():  # a bare path (which may hold "=")
            name, path = Path(str(item)).stem, str(item)
        name = name.strip()
        if not name or "/" in name:
            raise click.UsageError(f"--model expects [NAME=]PATH with a plain NAME, got {item!r}")
        if name in out:
            raise click.UsageError(f"--model: the name {name!r} is given twice")
        if not Path(path).is_file():
            raise click.UsageError(f"--model {name}: no file {path}")
        out[name] = path
    if not out:
        raise click.UsageError("give at least one --model [NAME=]PATH")
    return out


def run_suite(models: dict[str, str], cfg: SuiteConfig, out: Path, executor=None, progress=True) -> None:
    """Run (or resume) every (shift, model) evaluation of the suite; shift-major, so that a partial suite
    already pairs the models on its first shifts. Every file to resume from is checked first, so a file
    of another model or setting stops the suite before anything runs, not hours into it."""
    plan = []
    for shift in cfg.shifts:
        protocol = get_shift(shift).protocol(PROTOCOLS[cfg.protocol])
        for name, model in models.items():
            src = cfg.resume_path(out, name, shift)
            reuse = _resume_from(src, model, False, protocol, "network", {}, cfg.limit,
                                 what=f"suite, model {name!r}, shift {shift!r}")
            plan.append((shift, protocol, name, model, reuse))
    for shift, protocol, name, model, reuse in plan:
        path = cfg.path(out, name, shift)
        path.parent.mkdir(parents=True, exist_ok=True)

        def save(o, path=path):
            atomic_write_text(path, json.dumps(o, indent=1))

        o = evaluate_closed_loop(model, False, protocol, limit=cfg.limit, progress=progress,
                                 on_result=save, executor=executor, reuse=reuse)
        save(o)
        title = f"{name}: protocol {cfg.protocol}, shift {shift}, {len(o['trajectories'])} trajectories"
        atomic_write_text(path.with_suffix(".md"), markdown_table(o["summary"], title))


def _load(path: Path) -> dict | None:
    """An evaluation's JSON with at least one trajectory, or None where there is none yet."""
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        for t in d["trajectories"]:
            int(t["index"]), bool(t["success"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise click.ClickException(f"{path} is not a 'lyrn evaluate closed-loop' JSON file: {e}") from None
    return d if d["trajectories"] else None


def model_shas(models: dict[str, str]) -> dict[str, str | None]:
    """Each model's ``content_sha256`` (None where its file is missing)."""
    return {n: content_sha256(p) if Path(p).is_file() else None for n, p in models.items()}


def suite_rows(models: dict[str, str], cfg: SuiteConfig, out: Path, shas: dict | None = None) -> list[dict]:
    """One record per shift: each model's successes / trajectories (percent, Wilson 95 % interval; None
    where its file is missing; ``stale`` where the file was made by another model file than ``models``
    names) and every model after the first paired against the first on the trajectories both ran (None
    where the two files are not the same evaluation apart from the model)."""
    names = list(models)
    shas = model_shas(models) if shas is None else shas
    rows = []
    for shift in cfg.shifts:
        res = {n: _load(cfg.path(out, n, shift)) for n in names}
        row = {"shift": shift, "description": get_shift(shift).description,
               "target_percent": TARGETS.get(shift, TARGET_DEFAULT), "models": {}, "paired": {}}
        for n, d in res.items():
            if d is None:
                row["models"][n] = None
                continue
            k, total = sum(bool(t["success"]) for t in d["trajectories"]), len(d["trajectories"])
            sha = d.get("model_content_sha256")
            row["models"][n] = {"successes": k, "trajectories": total, "GSS_percent": 100.0 * k / total,
                                "GSS_ci95": wilson_interval(k, total), "model_content_sha256": sha,
                                "stale": shas[n] is not None and sha != shas[n]}
        base = res[names[0]]
        for n in names[1:]:
            row["paired"][n] = _paired(base, res[n])
        rows.append(row)
    return rows


def _paired(a: dict | None, b: dict | None) -> dict | None:
    """McNemar of B against A on their common trajectories, or None: a file missing, no common index, or
    the files differ in something other than the model (protocol, shift stream, control, u source) or
    in what a common index is (scene, start, mug count, seed)."""
    if a is None or b is None:
        return None
    differ = resume_mismatches(a, {**b, "model_content_sha256": a.get("model_content_sha256")})
    if [m for m in differ if not m.startswith("model_content_sha256")]:
        return None
    ta = {int(t["index"]): t for t in a["trajectories"]}
    tb = {int(t["index"]): t for t in b["trajectories"]}
    common = sorted(set(ta) & set(tb))
    if not common or not all(same_trajectory(ta[i], tb[i]) for i in common):
        return None
    c = mcnemar([bool(ta[i]["success"]) for i in common], [bool(tb[i]["success"]) for i in common])
    return {"trajectories": c.n, "difference_points": c.difference_points, "gained": c.b_only,
            "lost": c.a_only, "mcnemar_p": c.p_value}


def suite_markdown(names: list[str], rows: list[dict], cfg: SuiteConfig) -> str:
    head = ["shift", "target"] + [f"`{n}`" for n in names] + [f"`{n}` - `{names[0]}`" for n in names[1:]]
    lines = [f"Shift suite: protocol {cfg.protocol}, first {cfg.limit} trajectories of each shift "
             f"(grasp success; empty: no motion). Paired columns: the same trajectories, McNemar's exact p.",
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"`{r['shift']}` ({r['description']})", f"{r['target_percent']:.0f} %"]
        for n in names:
            m = r["models"][n]
            if m is None:
                cells.append("-")
                continue
            lo, hi = m["GSS_ci95"]
            mark = "" if m["GSS_percent"] >= r["target_percent"] else " (missed)"
            if m["stale"]:
                mark += " (stale: another model file)"
            if m["trajectories"] < cfg.limit:
                mark += f" (partial: {m['trajectories']} of {cfg.limit})"
            cells.append(f"{m['GSS_percent']:.1f} % ({m['successes']}/{m['trajectories']}, "
                         f"{lo:.1f}-{hi:.1f}){mark}")
        for n in names[1:]:
            p = r["paired"][n]
            cells.append("-" if p is None else f"{p['difference_points']:+.1f} pts on {p['trajectories']} "
                         f"(+{p['gained']} / -{p['lost']}, p = {p['mcnemar_p']:.2g})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table(models: dict[str, str], cfg: SuiteConfig, out: Path) -> str:
    names = list(models)
    shas = model_shas(models)
    rows = suite_rows(models, cfg, out, shas)
    md = suite_markdown(names, rows, cfg)
    atomic_write_text(Path(out) / "suite.md", md)
    atomic_write_text(Path(out) / "suite.json", json.dumps(
        {"suite": asdict(cfg), "rows": rows,
         "models": {n: {"path": p, "model_content_sha256": shas[n]} for n, p in models.items()}},
        indent=1) + "\n")
    return md


@click.command("suite")
@click.option("--model", "model_items", multiple=True, metavar="[NAME=]PATH", required=True,
              help="An ONNX model and the name of its results folder (default: the file's stem); repeatable, "
              "the first is the baseline of the paired columns.")
@click.option("--protocol", type=click.Choice(["table3", "dynamic"]), default=SuiteConfig.protocol,
              show_default=True, help="The protocol shape every shift is applied to.")
@click.option("--shifts", default=",".join(SuiteConfig.shifts), show_default=True,
              help="Comma-separated shift names, in table order.")
@click.option("--limit", type=int, default=SuiteConfig.limit, show_default=True,
              help="Trajectories per shift (the first N, balanced over mug counts).")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes.")
@executor_options
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="out/suite", show_default=True,
              help="Results folder: <out>/<name>/<protocol>-<shift>-<limit>.json, suite.md, suite.json.")
@click.option("--table-only", is_flag=True, help="Write the table from the files in --out; run nothing.")
def suite_cmd(model_items, protocol, shifts, limit, workers, executor, address, out_dir, table_only):
    """The shift suite for one or more models (resumable), and the table that pairs them."""
    models = parse_models(model_items)
    try:
        cfg = SuiteConfig(protocol, tuple(s.strip() for s in shifts.split(",") if s.strip()), limit)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    if protocol == "dynamic" and "empty" in cfg.shifts:
        raise click.UsageError("--shifts: empty has no dynamic shape (nothing to move)")
    out = Path(out_dir)
    if not table_only:
        run_suite(models, cfg, out, executor_from_options(executor, workers, address))
    click.echo(write_table(models, cfg, out))
    click.echo(f"wrote {out / 'suite.md'} and {out / 'suite.json'}")
