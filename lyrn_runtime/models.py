"""The models shipped with lyrn: the ONNX files of the repository's ``exports/`` folder and their model
cards, installed with the package as the data package ``lyrn_models`` (an editable install maps it onto
``exports/``; a source tree without an install falls back to that folder).

``path(name)`` is the file to give ``Policy.load`` (``DEFAULT_MODEL`` is the one to deploy);
``shipped()`` describes every model (size, ONNX header, ``lyrn.model_sha256`` digest and whether the file
still matches it, model card). ``lyrn models`` prints that list, ``lyrn models path NAME`` one file, and
``lyrn models stamp FILE`` writes a model's header (``model_file.ModelInfo``) and re-stamps its digest.
Files are read on the protobuf wire format (``model_meta``): listing needs neither onnx nor a session.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import click

from lyrn_runtime.errors import LyrnError
from lyrn_runtime.model_meta import DIGEST_KEY, ModelInfo, model_digest, read_header, read_props, stamp

DEFAULT_MODEL = "lyrn-edge"  #: the shipped model to deploy (its card: lyrn-edge.md)
PACKAGE = "lyrn_models"  #: the import name the shipped models are installed under
_SOURCE_EXPORTS = Path(__file__).resolve().parents[1] / "exports"


class UnknownModelError(LyrnError, LookupError):
    """No shipped model of that name (the message lists the shipped ones), or no shipped models at all."""


@dataclass(frozen=True)
class ShippedModel:
    """One shipped model as ``lyrn models`` lists it (sizes in bytes)."""

    name: str  # file stem, the name ``path`` takes
    path: Path
    bytes: int
    model_version: int  # ONNX model_version (0: not stamped)
    description: str  # ONNX doc_string
    producer: str  # "<producer_name> <producer_version>"
    model_sha256: str | None  # the lyrn.model_sha256 metadata entry
    digest_ok: bool  # the file's content matches model_sha256 (what Policy.load checks)
    card: Path | None  # the model card (.md) describing it

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(path=str(self.path), card=None if self.card is None else str(self.card))
        return d


def folder() -> Path:
    """The folder of the shipped models: the installed ``lyrn_models`` package, else the source tree's
    ``exports/``. Raises ``UnknownModelError`` when neither exists."""
    spec = importlib.util.find_spec(PACKAGE)
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    if _SOURCE_EXPORTS.is_dir():
        return _SOURCE_EXPORTS
    raise UnknownModelError(
        f"no shipped models: the {PACKAGE} package is not installed (reinstall lyrn: pip install lyrn)"
    )


def names() -> list[str]:
    """The names of the shipped models, sorted."""
    return sorted(p.stem for p in folder().glob("*.onnx"))


def path(name: str = DEFAULT_MODEL) -> Path:
    """The ONNX file of the shipped model ``name`` (``names()``), for ``Policy.load``."""
    p = folder() / f"{name}.onnx"
    if not p.is_file():
        raise UnknownModelError(f"no shipped model {name!r}; shipped: {', '.join(names()) or 'none'}")
    return p


def card(name: str) -> Path | None:
    """The model card of ``name``: ``<name>.md``, else that of the longest shipped name it extends
    (``lyrn-edge-int8`` -> ``lyrn-edge.md``)."""
    cards = {p.stem: p for p in folder().glob("*.md")}
    for stem in sorted(cards, key=len, reverse=True):
        if name == stem or name.startswith(stem + "-"):
            return cards[stem]
    return None


def describe(name: str) -> ShippedModel:
    """``ShippedModel`` of the shipped model ``name`` (reads the file once)."""
    p = path(name)
    data = p.read_bytes()
    try:
        header, props = read_header(data), read_props(data)
        ok = props.get(DIGEST_KEY) == model_digest(data)
    except ValueError as e:
        raise LyrnError(f"{p}: not a well-formed ONNX file ({e})") from None
    return ShippedModel(
        name=name,
        path=p,
        bytes=len(data),
        model_version=int(header["model_version"]),
        description=header["doc_string"],
        producer=f"{header['producer_name']} {header['producer_version']}".strip(),
        model_sha256=props.get(DIGEST_KEY),
        digest_ok=ok,
        card=card(name),
    )


def shipped() -> list[ShippedModel]:
    """Every shipped model, sorted by name."""
    return [describe(n) for n in names()]


# --- the command ------------------------------------------------------------------------------------------
def _row(m: ShippedModel) -> str:
    digest = f"{m.model_sha256[:12]}..." if m.model_sha256 else "none"
    state = "" if m.digest_ok else " (DOES NOT MATCH the file)"
    name = f"{m.name} (default)" if m.name == DEFAULT_MODEL else m.name
    return (
        f"{name}  v{m.model_version}  {m.bytes / 1e6:.1f} MB  {DIGEST_KEY} {digest}{state}\n"
        f"    {m.description or '(no description)'}\n"
        f"    {m.path}" + (f"  (card: {m.card.name})" if m.card else "")
    )


@click.group("models", invoke_without_command=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the list here (JSON).")
@click.pass_context
def models_cmd(ctx, json_path):
    """List the shipped models: name, version, size, digest, description and path. The one marked
    (default) is the model to deploy, the one lyrn_runtime.models.path() returns."""
    if ctx.invoked_subcommand is not None:
        return
    from lyrn_runtime.atomic import atomic_write_text

    models = shipped()
    for m in models:
        click.echo(_row(m))
    if json_path:
        doc = {"folder": str(folder()), "default": DEFAULT_MODEL, "models": [m.to_dict() for m in models]}
        atomic_write_text(json_path, json.dumps(doc, indent=2) + "\n")


@models_cmd.command("path", short_help="Print the ONNX file of a shipped model (default: the one to deploy).")
@click.argument("name", default=DEFAULT_MODEL)
def path_cmd(name):
    """Print the ONNX file of the shipped model NAME, e.g. for 'lyrn run --model "$(lyrn models path)"'."""
    click.echo(str(path(name)))


@models_cmd.command("stamp", short_help="Write a model's ONNX header and re-stamp its digest.")
@click.argument("model", type=click.Path(exists=True, dir_okay=False))
@click.option("--model-version", required=True, type=click.IntRange(1), help="ONNX model_version (integer).")
@click.option("--description", required=True, help="One-line description (ONNX doc_string).")
@click.option(
    "-o", "--output", type=click.Path(dir_okay=False), help="Write here instead of rewriting MODEL in place."
)
def stamp_cmd(model, model_version, description, output):
    """Write MODEL's header (producer lyrn and its version, model_version, doc_string) and re-stamp its
    lyrn.model_sha256 digest; the graph, weights and metadata stay byte for byte (atomic write)."""
    from lyrn_runtime.atomic import atomic_write_bytes

    try:
        info = ModelInfo(description=description, model_version=model_version)
    except ValueError as e:
        raise click.BadParameter(str(e)) from None
    src = Path(model)
    data = src.read_bytes()
    try:
        intact = read_props(data).get(DIGEST_KEY) == model_digest(data)
    except ValueError as e:
        raise LyrnError(f"{src}: not a well-formed ONNX file ({e})") from None
    if not intact:
        raise LyrnError(f"{src}: its content does not match its {DIGEST_KEY}; refusing to re-stamp it")
    out = Path(output) if output else src
    atomic_write_bytes(out, stamp(data, info))
    click.echo(f"wrote {out}: {info.producer_name} {info.producer_version}, model_version {model_version}")
