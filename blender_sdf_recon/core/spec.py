"""Settings fields with the metadata the panel, the CLI and validation are generated from.

Each field of a settings dataclass is made with :func:`spec`: ``label``, ``help``,
``min``/``max`` (hard limits, enforced by :func:`check_value`), ``choices``
(``[(id, label, description), ...]`` for enums), ``advanced`` (panel sub-section), ``cli`` (the
option name when it is not ``--field-name``) and ``ui`` (False: not in the panel). The choice
lists here are shared by several methods.
"""

from __future__ import annotations

import math
from dataclasses import field

import numpy as np

from .errors import SDFReconError

DEVICES = [
    ("cpu", "CPU", "Train on the processor"),
    ("cuda", "CUDA", "Train on an NVIDIA GPU (needs a CUDA build of torch)"),
    ("mps", "Apple MPS", "Train on an Apple-silicon GPU"),
    ("auto", "Automatic", "CUDA, then MPS, else CPU"),
]
PRECISIONS = [
    ("auto", "Automatic", "bfloat16 where the hardware supports it, else float32"),
    ("fp32", "float32", "Full precision everywhere"),
    ("bf16", "bfloat16", "bfloat16 autocast for training and evaluation (falls back to float32 "
                         "where unsupported)"),
]
ACTIVATIONS = [
    ("prelu", "PReLU", "One learnable slope shared by all channels (DeepSDF)"),
    ("relu", "ReLU", "Rectified linear"),
    ("softplus", "Softplus", "Smooth ReLU (beta 100), pairs with geometric initialisation"),
    ("silu", "SiLU", "x * sigmoid(x): smooth like Softplus, about 3x cheaper on CPUs"),
    ("ssilu10", "SiLU (beta 10)", "x * sigmoid(10 x): a smooth ReLU that keeps geometric "
                                  "initialisation working"),
    ("ssilu30", "SiLU (beta 30)", "x * sigmoid(30 x): closer to ReLU"),
    ("ssilu50", "SiLU (beta 50)", "x * sigmoid(50 x): closer still"),
]
SCHEDULES = [
    ("step", "Step", "Multiply the learning rate by gamma at the milestone epochs"),
    ("onecycle", "One cycle", "Warm up then anneal (cosine) over the whole run"),
    ("constant", "Constant", "No schedule"),
]


def spec(default, help: str, *, label: str | None = None, min=None, max=None, choices=None,
         advanced: bool = False, cli: str | None = None, ui: bool = True, subtype: str = "NONE",
         factory=None, cli_type: str | None = None):
    """A dataclass field with the metadata the UI and CLI generators read (``cli_type``: a
    parser from :data:`CLI_TYPES` for the command line instead of the default's type)."""
    meta = {"help": help, "label": label, "min": min, "max": max, "choices": choices,
            "advanced": advanced, "cli": cli, "ui": ui, "subtype": subtype,
            "cli_type": cli_type}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------------
# the machine settings: device, threads and seed mean the same in every learned model and
# method, so each settings dataclass takes these three fields from here (one default, one
# range, one thread rule: runtime.training_threads) and only says what the field is for


#: what ``threads = 0`` means, everywhere
THREADS_AUTOMATIC = ("0: automatic (one fewer than the machine's cores, at least one: training "
                     "shares the machine with Blender, and a thread that waits for a busy core "
                     "stalls every step; bench/threads_bench.py)")


def device_spec(purpose: str = "Where to train and evaluate", *, choices=None,
                cli: str | None = None):
    """The ``device`` field: cpu by default, set on the command line (not in the panel's
    settings: the panel has its own device choice)."""
    return spec("cpu", purpose, choices=choices or DEVICES, ui=False, label="Device", cli=cli)


def threads_spec(purpose: str = "CPU threads torch trains with", *, cli: str | None = None):
    """The ``threads`` field: 0 (automatic) by default, an advanced setting."""
    return spec(0, f"{purpose}; {THREADS_AUTOMATIC}", min=0, max=1024, advanced=True,
                label="Threads", cli=cli)


def seed_spec(purpose: str = "Random seed: the same input and seed give the same result on "
                             "the CPU"):
    """The ``seed`` field: 0 by default, any 31-bit value."""
    return spec(0, purpose, min=0, max=2**31 - 1, label="Seed")


def check_value(name: str, value, default, meta, called: str | None = None) -> None:
    """Raise :class:`SDFReconError` unless ``value`` fits a field whose default is
    ``default``: the same type (a whole number for an int field, true or false for a switch), a
    finite number (NaN and infinity compare False with every bound, so they are refused by
    name), within ``min``/``max``, one of the ``choices``. The message names the setting as
    ``called`` (a command line's ``--option``), else ``setting 'name'``."""
    who = called or f"setting '{name}'"
    if meta.get("choices"):
        ids = [c[0] for c in meta["choices"]]
        if value not in ids:
            raise SDFReconError(f"{who} is {value!r}; choose one of "
                                f"{', '.join(ids)}.")
        return
    if isinstance(default, bool):
        if not isinstance(value, (bool, np.bool_)):
            raise SDFReconError(f"{who} is {value!r}; it must be true or false.")
        return
    if isinstance(default, str):
        if not isinstance(value, str):
            raise SDFReconError(f"{who} is {value!r}; it must be text.")
        return
    if isinstance(default, int):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise SDFReconError(f"{who} is {value!r}; it must be a whole number.")
    elif isinstance(default, float):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer,
                                                                          np.floating)):
            raise SDFReconError(f"{who} is {value!r}; it must be a number.")
        if not math.isfinite(value):
            raise SDFReconError(f"{who} is {value}; it must be a finite number.")
    else:
        return
    if meta.get("min") is not None and value < meta["min"]:
        raise SDFReconError(f"{who} is {value}; it must be at least {meta['min']}.")
    if meta.get("max") is not None and value > meta["max"]:
        raise SDFReconError(f"{who} is {value}; it must be at most {meta['max']}.")


def option(name: str, meta) -> str:
    """The command-line option of a field: its ``cli`` name, else ``--field-name``."""
    return meta.get("cli") or "--" + name.replace("_", "-")


def add_argument(group, f, dest: str) -> None:
    """Add field ``f`` (a dataclass field made with :func:`spec`) to an argparse ``group`` as
    its option, default None (so the caller can tell what was given): a switch for a bool,
    the choices for an enum, else the default's type."""
    import argparse

    meta = f.metadata
    help_text = f"{meta.get('help', '')} (default: {f.default!r})".replace("%", "%%")
    kwargs = {"dest": dest, "default": None, "help": help_text}
    if isinstance(f.default, bool):
        kwargs["action"] = argparse.BooleanOptionalAction
    elif meta.get("choices"):
        kwargs["choices"] = [c[0] for c in meta["choices"]]
    elif meta.get("cli_type"):
        kwargs["type"] = CLI_TYPES[meta["cli_type"]]
        kwargs["metavar"] = f.name.upper()
    else:
        kwargs["type"] = type(f.default)
        kwargs["metavar"] = f.name.upper()
    group.add_argument(option(f.name, meta), **kwargs)


def add_arguments(parser, cls, prefix: str) -> None:
    """One option per field of settings dataclass ``cls`` (see :func:`add_argument`), stored
    as ``prefix + name``."""
    for f, _meta in iter_fields(cls):
        add_argument(parser, f, prefix + f.name)


def from_arguments(cls, ns, prefix: str):
    """A ``cls`` from the options :func:`add_arguments` added: its defaults, and every option
    given, checked (a refusal names the option)."""
    values = {}
    for f, meta in iter_fields(cls):
        value = getattr(ns, prefix + f.name, None)
        if value is not None:
            check_value(f.name, value, f.default, meta, called=option(f.name, meta))
            values[f.name] = value
    return cls(**values)


def _resolution(text: str) -> int:
    """'auto' -> 0 (the automatic resolution), else a whole number."""
    import argparse

    if text.strip().lower() == "auto":
        return 0
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto' or a whole number") from None


#: command-line parsers a field can name with ``spec(cli_type=...)``
CLI_TYPES = {"resolution": _resolution}


def iter_fields(cls):
    """(field, metadata) of the plain fields of a settings dataclass (for
    ReconstructionSettings: the common ones; each method's are its group's)."""
    from dataclasses import fields

    for f in fields(cls):
        yield f, f.metadata
