"""The one description of every reconstruction setting.

The panel's PropertyGroups, the CLI's options and the Python API are all generated from (or
checked against) these dataclasses, so they cannot drift apart. The fields common to every run
are :class:`ReconstructionSettings`'s; each method's own settings are its registered dataclass
(``core/methods/``), reached as ``settings.<method id>`` (``settings.neural.epochs``). Field
metadata: see :mod:`.spec`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, fields

from . import methods as _methods
from .errors import SDFReconError
from .meshing.grid import DEFAULT_PADDING
from .methods.neural import (  # noqa: F401  (re-exported: the public names of before)
    NEURAL_PRESETS,
    PRESETS,
    TARGETS,
    NeuralSettings,
    neural_preset,
)
from .methods.poisson import PoissonSettings  # noqa: F401
from .methods.tangent import TangentSettings  # noqa: F401
from .spec import (  # noqa: F401
    ACTIVATIONS,
    DEVICES,
    PRECISIONS,
    SCHEDULES,
    add_argument,
    check_value,
    iter_fields,
    option,
    seed_spec,
    spec,
)

#: [(id, label, description)] of every registered method (a live list)
METHODS = _methods.CHOICES
NORMAL_MODES = [
    ("given", "Use given", "Use the normals stored with the points"),
    ("estimate", "Estimate", "Estimate and orient normals from the positions (PCA + MST)"),
    ("repair", "Repair", "Keep the normals' directions but fix inconsistently flipped ones"),
]


class _Live(Mapping):
    """A read-only mapping computed from the method registry each time it is read."""

    def __init__(self, build):
        self._build = build

    def __getitem__(self, key):
        return self._build()[key]

    def __iter__(self):
        return iter(self._build())

    def __len__(self):
        return len(self._build())


#: method id -> label
METHOD_LABELS = _Live(lambda: {m.id: m.label for m in _methods.REGISTRY.values()})
#: method id -> its settings dataclass (``settings.<id>``)
GROUPS = _Live(_methods.groups)


@dataclass
class _Common:
    """The settings every method shares."""

    method: str = spec("tangent", "Reconstruction method", choices=METHODS, label="Method")
    resolution: int = spec(0, "Grid cells along the longest side of the padded bounding box; "
                           "0 (the command line's 'auto'): chosen from the point spacing, the "
                           "method and the memory limit (the panel shows the grid)", min=0,
                           max=2048, label="Resolution", cli_type="resolution")
    padding: float = spec(DEFAULT_PADDING, "Empty margin added on every side, as a fraction of "
                          "the longest side of the points' bounding box", min=0.0, max=2.0,
                          label="Padding")
    adaptive: bool = spec(True, "Coarse-to-fine extraction: evaluate the field finely only near "
                          "the surface (same surface, far fewer evaluations)", label="Adaptive",
                          advanced=True)
    normals: str = spec("given", "Where the normals come from", choices=NORMAL_MODES,
                        label="Normals")
    remove_outliers: bool = spec(
        True, "Drop stray points before the grid is sized: points much farther from their "
        "neighbours than the cloud's typical spacing, and small groups detached from the rest "
        "outside its bounding box (the count is in the report). Off: every point is kept, and "
        "a bounding box dominated by a few far points is only warned about",
        label="Remove Outliers")
    colour: bool = spec(True, "Carry the points' colour and intensity onto the mesh: each "
                        "vertex gets the mean of its nearest points' values, weighted by "
                        "1/(distance^2 + spacing^2), mixed in linear colour (off: a grey mesh)",
                        label="Carry Colours")
    normal_neighbors: int = spec(8, "Neighbours used to estimate or repair normals", min=3,
                                 max=200, label="Normal Neighbours", advanced=True)
    seed: int = seed_spec("Random seed: the same input and seed give the same mesh on the CPU")
    max_memory_gb: float = spec(8.0, "Refuse jobs whose estimated memory use exceeds this "
                                "(jobs that need more than 90 % of the free memory are "
                                "refused too)",
                                min=0.1, max=1024.0, label="Memory Limit (GB)", advanced=True)


# the registry refuses a method whose options clash with these (methods.register)
_methods.TAKEN_OPTIONS.update("--" + f.name.replace("_", "-") for f in fields(_Common))


class ReconstructionSettings(_Common):
    """Everything that decides the output of one reconstruction: the common fields (a
    dataclass's) and one settings object per registered method, ``settings.<id>``, passed by
    keyword or defaulted (``ReconstructionSettings(method="neural",
    neural=neural_preset("reference"))``). Copy with ``copy.deepcopy`` and serialise with
    :meth:`to_dict`: ``dataclasses.replace``/``asdict`` see only the common fields."""

    def __init__(self, *args, **kwargs):
        groups = {}
        for name, cls in _methods.groups().items():
            value = kwargs.pop(name, None)
            groups[name] = cls() if value is None else value
        super().__init__(*args, **kwargs)
        self.__dict__.update(groups)

    def __getattr__(self, name):
        # only reached when the attribute is missing: a method registered after this object
        # was made gets its defaults
        if not name.startswith("_") and name in _methods.groups():
            return self.group(name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    def group(self, name: str):
        """The settings of method ``name`` (made with its defaults if this object predates the
        method's registration)."""
        value = self.__dict__.get(name)
        if value is None:
            value = _methods.groups()[name]()
            self.__dict__[name] = value
        return value

    def __eq__(self, other):
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __repr__(self):
        common = ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in fields(_Common))
        groups = ", ".join(f"{name}={self.group(name)!r}" for name in _methods.groups())
        return f"ReconstructionSettings({common}, {groups})"

    def to_dict(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in fields(_Common)}
        for name in _methods.groups():
            data[name] = dataclasses.asdict(self.group(name))
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> ReconstructionSettings:
        """Settings from :meth:`to_dict`'s output; unknown keys (a newer version's, or a method
        not installed here) are ignored."""
        kwargs = {}
        for f in fields(_Common):
            if f.name in data:
                kwargs[f.name] = data[f.name]
        for name, sub in _methods.groups().items():
            if isinstance(data.get(name), dict):
                known = {g.name for g in fields(sub)}
                kwargs[name] = sub(**{k: v for k, v in data[name].items() if k in known})
        return cls(**kwargs)


def validate(settings: ReconstructionSettings) -> ReconstructionSettings:
    """Raise :class:`SDFReconError` naming the first setting of the wrong type, not finite, or
    outside its allowed range."""
    def check(obj, prefix=""):
        for f, meta in iter_fields(type(obj)):
            check_value(prefix + f.name, getattr(obj, f.name), f.default, meta)
    check(settings)
    if 0 < settings.resolution < 8:
        raise SDFReconError(f"setting 'resolution' is {settings.resolution}; give 0 (automatic) "
                            "or 8 to 2048.")
    for name in _methods.groups():
        group = settings.group(name)
        check(group, name + ".")
        if hasattr(group, "check"):
            group.check()
    chosen = _methods.REGISTRY.get(settings.method)
    if chosen is not None and chosen.check is not None:
        chosen.check(settings)
    return settings
