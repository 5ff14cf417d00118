"""The ``lyrn`` command. Subcommands are imported lazily, so ``lyrn --help`` and the runtime
commands never import torch or pybullet unless the chosen command needs them.

One place turns the errors a user can fix into a one-line ``Error: ...`` on stderr with exit status 1
(``LazyGroup.invoke``, through ``user_message``): every ``lyrn_runtime.errors.LyrnError`` (a bad dataset,
calibration, model, checkpoint, camera, robot URL or connection, a failed solve), a file that is missing,
unreadable or of the wrong kind, and a missing optional extra (with its ``pip install`` line). Any other
exception is a bug and keeps its traceback."""

from __future__ import annotations

import importlib

import click

from lyrn_runtime.errors import LyrnError

# name -> "module:attribute" of a click command or group; each lives next to the code it drives.
_COMMANDS = {
    "bench": ("lyrn_runtime.bench:bench_cmd", "Latency of every runtime stage and of the clustering."),
    "bench-preset": ("lyrn_train.bench_presets:bench_preset_cmd", "'lyrn bench' on a random-weight preset."),
    "calibrate": ("calibration.cli:calibrate", "Calibrate camera intrinsics, camera pose and table height."),
    "dagger": ("lyrn_train.dagger:dagger_cmd", "Label the states a policy visits in closed loop (DAgger)."),
    "datagen": ("lyrn_train.datagen:datagen_cmd", "Generate a labelled dataset in the simulator."),
    "evaluate": ("lyrn_runtime.cli:evaluate", "Offline (Table I) and closed-loop (Table III) evaluation."),
    "export": ("lyrn_train.export:export_cmd", "Export a checkpoint's single-branch network to ONNX."),
    "pose": ("lyrn_train.pose_cli:pose_cmd", "The pose-estimation baseline (PBVS): train, export."),
    "pipeline": ("lyrn_train.pipeline:pipeline_cmd", "Re-create a model from a recipe (resumable stages)."),
    "quantize": ("lyrn_train.quantize:quantize_cmd", "int8 variant of an exported model, against fp32."),
    "models": ("lyrn_runtime.models:models_cmd", "The shipped models: name, version, size, digest, path."),
    "run": ("lyrn_runtime.run:run_cmd", "Run the closed loop in the simulator or on a real UR5."),
    "sim": ("lyrn_runtime.sim.commands:sim", "Simulator tools: snapshots and oracle grasp checks."),
    "train": ("lyrn_train.train:train_cmd", "Train a LyRN network on a generated dataset."),
}

_EVALUATE = {
    "offline": ("lyrn_train.evaluate:offline_cmd", "Table I metrics of a checkpoint on a dataset."),
    "closed-loop": ("lyrn_train.closed_loop:closed_loop_cmd", "Table III protocol in the simulator."),
    "pose": ("lyrn_train.pose_evaluate:pose_eval_cmd", "ADD-S and Table II figures of the pose baseline."),
    "compare": ("lyrn_train.compare:compare_cmd", "Paired comparison of two closed-loop results (McNemar)."),
    "suite": ("lyrn_train.suite:suite_cmd", "The shift suite for one or more models, paired (resumable)."),
    "frames": ("lyrn_train.frame_check:frames_cmd", "Share of no_target steps on frames without a mug."),
    "faults": (
        "lyrn_train.faults:faults_cmd",
        "Fault-injection campaign: the safety contract in closed loop.",
    ),
}


#: top-level module of an optional dependency -> (distribution, the lyrn extra that installs it)
_EXTRAS = {
    "pybullet": ("pybullet", "sim"),
    "torch": ("torch", "train"),
    "onnx": ("onnx", "train"),
    "ray": ("ray", "cluster"),
    "rtde_control": ("ur_rtde", "rtde"),
    "rtde_receive": ("ur_rtde", "rtde"),
    "dashboard_client": ("ur_rtde", "rtde"),
    "scipy": ("scipy", "sim"),  # the simulator's rotations; the calibration solver's, see _COMMAND_EXTRAS
}
#: (subcommand, top-level module) -> the extra to name instead of ``_EXTRAS``'s for that subcommand
_COMMAND_EXTRAS = {("calibrate", "scipy"): "calibrate"}
_FILE_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def install_hint(e: ImportError, command: str | None = None) -> str | None:
    """``"<dist> is not installed ...: pip install 'lyrn[<extra>]'"`` when ``e`` is the import of an optional
    dependency (by the subcommand ``command``, when known), else None."""
    module = (e.name or "").split(".")[0]
    dist_extra = _EXTRAS.get(module)
    if dist_extra is None:
        return None
    dist, extra = dist_extra
    extra = _COMMAND_EXTRAS.get((command, module), extra)
    return f"{dist} is not installed (needed by this command): pip install 'lyrn[{extra}]'"


def user_message(e: BaseException, command: str | None = None) -> str | None:
    """The one-line message of an error the user can act on (see the module doc), None for a bug."""
    if isinstance(e, LyrnError):
        return str(e)
    if isinstance(e, _FILE_ERRORS):
        return f"{e.strerror}: {e.filename}" if e.filename and e.strerror else str(e)
    if isinstance(e, ImportError):
        return install_hint(e, command)
    return None


def _resolve(spec: str):
    module, attr = spec.split(":")
    return getattr(importlib.import_module(module), attr)


class LazyGroup(click.Group):
    """A click group whose subcommands are imported only when invoked (or asked for help)."""

    def __init__(self, *args, lazy: dict | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy = lazy or {}

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self.lazy))

    def get_command(self, ctx, name):
        if name in self.lazy:
            return _resolve(self.lazy[name][0])  # a missing extra is reported by ``invoke``
        return super().get_command(ctx, name)

    def invoke(self, ctx):
        """Run the chosen subcommand; a user error (``user_message``) becomes a ``click.ClickException``,
        which click prints as one ``Error:`` line on stderr with exit status 1."""
        try:
            return super().invoke(ctx)
        except Exception as e:
            message = user_message(e, ctx.invoked_subcommand)
            if message is None:
                raise
            raise click.ClickException(message) from e

    def format_commands(self, ctx, formatter):
        rows = [(n, self.lazy[n][1]) for n in sorted(self.lazy)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


@click.group(cls=LazyGroup, lazy=_COMMANDS)
@click.version_option(package_name="lyrn")
def main():
    """lyrn: the Lyapunov Reaching Network, from simulated data to an ONNX edge runtime driving a UR5."""


@click.group(cls=LazyGroup, lazy=_EVALUATE)
def evaluate():
    """Evaluate a model offline (Table I) or in closed loop in the simulator (Table III)."""


if __name__ == "__main__":
    main()
