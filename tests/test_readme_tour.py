"""benchmarks/readme_tour.py: the README's quick tour is parsed into real commands, scaled down only in
its sizes."""

from pathlib import Path

import click
import pytest

from lyrn_runtime import cli

ROOT = Path(__file__).resolve().parents[1]




def _resolve(words):
    """The click command the leading words name in ``lyrn`` (KeyError if none); the words after a
    command that is not a group are its arguments."""
    ctx, cmd = click.Context(cli.main), cli.main
    for w in words:
        if not isinstance(cmd, click.Group):
            break
        sub = cmd.get_command(ctx, w)
        if sub is None:
            if cmd is cli.main:
                raise KeyError(" ".join(words))
            break  # a group that takes arguments of its own
        cmd = sub
    return cmd


def test_every_tour_line_is_a_lyrn_command_whose_options_exist_at_both_scales(benchmark_script):
    mod = benchmark_script("readme_tour")
    cmds = mod.tour_commands((ROOT / "README.md").read_text())
    assert len(cmds) >= 15 and cmds[0][:3] == ["lyrn", "sim", "snapshot"]
    for scale in ("written", "smoke"):
        for argv in (mod.at_scale(c, scale) for c in cmds):
            cmd = _resolve(mod._words(argv))
            known = {o for p in cmd.params for o in getattr(p, "opts", [])}
            given = [a for a in argv if a.startswith("-")]
            assert set(given) <= known, (argv, set(given) - known)


def test_smoke_scale_changes_only_sizes_and_keeps_datagen_inspect_apart(benchmark_script):
    mod = benchmark_script("readme_tour")
    gen = ["lyrn", "datagen", "--scenes", "4000", "--out", "data/edge"]
    assert mod.at_scale(gen, "smoke") == ["lyrn", "datagen", "--scenes", "10", "--out", "data/edge"]
    assert mod.at_scale(gen, "written") == gen
    inspect = ["lyrn", "datagen", "inspect", "data/edge", "--index", "7"]
    assert mod.at_scale(inspect, "smoke") == inspect
    t3 = mod.at_scale(["lyrn", "evaluate", "closed-loop", "--json", "x.json"], "smoke")
    assert t3[-2:] == ["--limit", "2"]


def test_tour_parser_joins_continuations_and_refuses_other_programs(benchmark_script):
    mod = benchmark_script("readme_tour")
    md = "## Quick tour\n\n```bash\nlyrn train --data a \\\n    --epochs 3   # fine-tune\n```\n"
    assert mod.tour_commands(md) == [["lyrn", "train", "--data", "a", "--epochs", "3"]]
    with pytest.raises(ValueError, match="'lyrn' command"):
        mod.tour_commands("## Quick tour\n\n```bash\nrm -rf out\n```\n")
    with pytest.raises(ValueError, match="Quick tour"):
        mod.tour_commands("# nothing here\n")
    prose = "## Quick tour\n\nSome words.\n\n```bash\nlyrn bench\n```\n"
    assert mod.tour_commands(prose) == [["lyrn", "bench"]]
    with pytest.raises(ValueError, match="Quick tour"):  # a block in the next section is not the tour's
        mod.tour_commands("## Quick tour\n\nwords\n\n## Next\n\n```bash\nlyrn bench\n```\n")


def test_a_failing_command_stops_the_tour_with_its_output(tmp_path, benchmark_script):
    mod = benchmark_script("readme_tour")
    fake = tmp_path / "lyrn"
    fake.write_text("#!/bin/sh\necho \"ran $*\"\n[ \"$1\" != fail ]\n")
    fake.chmod(0o755)
    rows = mod.run_tour([["lyrn", "ok"], ["lyrn", "fail"], ["lyrn", "never"]], tmp_path, str(fake),
                        echo=lambda *a, **k: None)
    assert [r["returncode"] for r in rows] == [0, 1] and "ran fail" in rows[1]["output_tail"]
