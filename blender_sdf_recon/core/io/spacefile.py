"""What every shape-space model (DeepSDF, IM-NET, ONet, SAP) shares in its settings and its
files: presets, settings checked like user input, the header of a space file, the header's
settings / names / history read back, and the per-shape latent codes of the models that have
them. No torch here."""

from __future__ import annotations

import json
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from ..errors import ModelFileError, ResourceError, SDFReconError
from ..spec import check_value

SPACE_FORMAT = "blender_sdf_recon.space"
SPACE_VERSION = 1
#: settings a preset never sets (they say where and how to run, not what is learned)
NOT_PRESET = ("preset", "seed", "device", "threads")
#: settings that say only where a model ran, never what it learned
RUN_ONLY = ("device", "threads")
#: training shapes (codes) a space may hold: bounds a file's name list and code table
MAX_SHAPES = 100_000
#: characters of one shape name (names travel in the file's JSON header, which modelfile bounds)
MAX_NAME_LENGTH = 128


def check_fields(settings) -> None:
    """Every field of a settings dataclass against its spec (type, range, choices)."""
    for f in fields(settings):
        check_value(f.name, getattr(settings, f.name), f.default, f.metadata)


def learned_settings(settings) -> dict:
    """A settings dataclass as a dict without :data:`RUN_ONLY`: two models whose learned
    settings are equal were trained alike, wherever they ran."""
    return {k: v for k, v in asdict(settings).items() if k not in RUN_ONLY}


def check_size(count: int, most: int, network: str, advice: str) -> None:
    """Refuse to build ``network`` when its ``count`` weights exceed ``most``."""
    if count > most:
        raise ResourceError(f"the {network} has {count:,} weights, more than the {most:,} "
                            f"this add-on builds. {advice}")


def defaults(settings_cls, not_preset=NOT_PRESET) -> dict:
    """The field defaults a preset holds (the ``fast`` presets are the defaults)."""
    return {f.name: f.default for f in fields(settings_cls) if f.name not in not_preset}


def make_preset(settings_cls, presets, label, name: str, **overrides):
    """Checked ``settings_cls`` of preset ``name`` ("custom": the fast values), then
    ``overrides``; unknown presets and settings are refused, naming them."""
    base = "fast" if name == "custom" else name
    if base not in presets:
        raise SDFReconError(f"unknown {label} preset '{name}'; choose one of fast, reference, "
                            "custom.")
    values = dict(presets[base])
    known = {f.name for f in fields(settings_cls)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise SDFReconError(f"unknown {label} setting(s) {', '.join(unknown)}.")
    values.update(overrides)
    values.setdefault("preset", name)
    return settings_cls(**values).check()


def settings_from(cls, text):
    """``cls`` from a file's JSON text, each value checked like user input (ValueError or
    SDFReconError otherwise)."""
    values = json.loads(text)
    if not isinstance(values, dict):
        raise ValueError("the settings are not a JSON object")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"unknown setting(s) {', '.join(map(str, unknown))[:80]}")
    for name, value in values.items():
        check_value(name, value, known[name].default, known[name].metadata)
    return cls(**values).check()


def check_names(names) -> list[str]:
    if not isinstance(names, list) or not names:
        raise ValueError("the shape names are not a non-empty list")
    if len(names) > MAX_SHAPES:
        raise ValueError(f"{len(names):,} shapes is more than {MAX_SHAPES:,}")
    for n in names:
        if not isinstance(n, str) or not 0 < len(n) <= MAX_NAME_LENGTH:
            raise ValueError(f"shape name {str(n)[:40]!r} is not text of 1 to "
                             f"{MAX_NAME_LENGTH} characters")
    if len(set(names)) != len(names):
        raise ValueError("two shapes have the same name")
    return list(names)


def header(kind: str, settings, names, history: dict, keep=None) -> dict:
    """The metadata a space file of ``kind`` starts with (``keep``: the history keys saved)."""
    from dataclasses import asdict

    hist = {k: v for k, v in (history or {}).items() if keep is None or k in keep}
    return {"format": SPACE_FORMAT, "version": SPACE_VERSION, "kind": kind,
            "settings": json.dumps(asdict(settings), sort_keys=True), "names": list(names),
            "history": json.dumps(hist, default=float)}


def check_header(p: Path, meta, kind: str) -> None:
    """Refuse a file that is not a space of ``kind`` written by this format version."""
    if not isinstance(meta, dict) or meta.get("format") != SPACE_FORMAT:
        raise ModelFileError(f"{p.name}: not a shape space saved by blender_sdf_recon.")
    if meta.get("version") != SPACE_VERSION:
        raise ModelFileError(f"{p.name}: saved by an incompatible version (format "
                             f"{meta.get('version')!r:.20}, this add-on reads {SPACE_VERSION}).")
    if meta.get("kind") != kind:
        raise ModelFileError(f"{p.name}: a shape space of kind {meta.get('kind')!r:.40}, not "
                             f"'{kind}'; load it with the model it was made by.")


def read_header(p: Path, meta, kind: str, settings_cls, what: str = "networks",
                max_code_values: int | None = None, extra=None):
    """(settings, names, history, extra's result) of a space file, everything checked like user
    input: a damaged value is a :class:`ModelFileError` naming the file. ``max_code_values``
    bounds names x latent_dim; ``extra(meta, settings, names)`` reads a model's own entries
    inside the same checks."""
    check_header(p, meta, kind)
    try:
        s = settings_from(settings_cls, meta["settings"])
        names = check_names(meta["names"])
        if max_code_values is not None and len(names) * s.latent_dim > max_code_values:
            raise ValueError(f"{len(names):,} codes of {s.latent_dim} numbers is more than "
                             f"{max_code_values:,}")
        history = json.loads(meta.get("history", "{}"))
        history = history if isinstance(history, dict) else {}
        more = extra(meta, s, names) if extra is not None else None
    except ResourceError as exc:
        raise ModelFileError(f"{p.name}: the {what} in it: {exc}") from None
    except (KeyError, TypeError, ValueError, SDFReconError) as exc:
        raise ModelFileError(f"{p.name}: the space's settings are damaged ({exc}).") from None
    return s, names, history, more


class LatentCodes:
    """The training shapes' codes of a space with a latent code per shape (``self.codes``
    (shapes, latent_dim) float32, ``self.names``, ``self.settings.latent_dim``)."""

    #: what the errors call a code
    code_noun = "latent code"

    @property
    def latent_dim(self) -> int:
        return int(self.settings.latent_dim)

    def code(self, name_or_index) -> np.ndarray:
        """The training code of a shape (by name or row), as a float32 copy (latent_dim,)."""
        if isinstance(name_or_index, str):
            if name_or_index not in self.names:
                raise SDFReconError(f"no training shape named '{name_or_index}' in this space.")
            name_or_index = self.names.index(name_or_index)
        return self.codes[int(name_or_index)].copy()

    def _code(self, code) -> np.ndarray:
        z = np.asarray(code, dtype=np.float32).reshape(-1)
        if z.shape != (self.latent_dim,) or not np.isfinite(z).all():
            raise SDFReconError(f"a {self.code_noun} of this space is {self.latent_dim} finite "
                                f"numbers; got shape {np.shape(code)}.")
        return z

    def nearest(self, code) -> tuple[str, float]:
        """The training shape whose code is closest to ``code`` (Euclidean, latent units)."""
        d = np.linalg.norm(self.codes - self._code(code)[None], axis=1)
        i = int(np.argmin(d))
        return self.names[i], float(d[i])
