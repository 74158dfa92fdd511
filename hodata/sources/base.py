"""The interface every dataset source implements.

A source knows one dataset's on-disk layout and nothing about shards. It

* takes its options as a frozen dataclass (``Options``), validated when it is made,
* validates its root (``__init__``; raise UsageError for a tree that is not the dataset),
* enumerates the ordered candidate samples of a preset (``enumerate`` returns ``Candidates``:
  cheap — it may read per-sequence metadata, never images),
* optionally filters candidates (``filter_rows``; reads annotations only) through the stages
  its preset carries (``Preset.filters``, data),
* names the model file of each object (``object_paths``),
* reads one planned sample into the schema (``read``; raise SampleError for a bad sample).

Presets are data (``PRESETS``): what the split is, its official size, its filters.
"""

from __future__ import annotations

import argparse
import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from hodata import schema
from hodata.errors import SampleError, UsageError
from hodata.schema import Sample


def _plain(v):
    """A JSON-shaped copy (tuples become lists), so a fingerprint equals its own JSON round trip."""
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


@dataclass(frozen=True)
class FilterStage:
    """One filter of a preset, as the manifest's funnel records it: constant parameters in
    ``params``; parameters that come from the source's options in ``option_params`` as
    (parameter name, options field) pairs."""

    name: str
    definition: str
    params: tuple[tuple[str, object], ...] = ()
    option_params: tuple[tuple[str, str], ...] = ()

    def describe(self, options: "SourceOptions") -> dict:
        params = {**dict(self.params), **{k: getattr(options, f) for k, f in self.option_params}}
        return {"name": self.name, "params": _plain(params), "definition": self.definition}


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    official_size: int | None = None
    filters: tuple[FilterStage, ...] = ()  # applied in order
    params: dict = field(default_factory=dict)

    @property
    def filter_names(self) -> tuple[str, ...]:
        return tuple(st.name for st in self.filters)


@dataclass(frozen=True)
class SourceOptions:
    """Options of a source that change its output. Subclasses add fields (named as their
    ``convert`` flags: ``contact_mm`` for ``--contact-mm``) and checks; a value of None means
    "not given" and is left out of the fingerprint."""

    mano_dir: str | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Path):
                object.__setattr__(self, f.name, str(v))
            elif isinstance(v, list):
                object.__setattr__(self, f.name, tuple(v))
        self.check()

    def check(self) -> None:
        """Raise UsageError (naming the flag) for a bad value."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "SourceOptions":
        """The options of a ``convert`` command line (``mano_dir`` is resolved by the caller)."""
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
                      if f.name != "mano_dir" and getattr(args, f.name, None) is not None})

    @classmethod
    def from_dict(cls, values: dict | None) -> "SourceOptions":
        names = {f.name for f in dataclasses.fields(cls)}
        for k in values or {}:
            if k not in names:
                from hodata.errors import unknown

                raise unknown("option", k, sorted(names))
        return cls(**(values or {}))

    def to_dict(self) -> dict:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}


@dataclass
class Candidates:
    """What ``enumerate`` found: the ordered candidates as columns (``key``, ``object_id``, the id
    columns, then private columns that only ``read`` and ``filter_rows`` use and that never reach
    the index), sequence-level rejects (dicts with ``reason``), selections made while enumerating
    (funnel stages with ``stage``, ``params`` and ``count``) and the number of candidates before
    those selections."""

    columns: dict[str, list]
    private: tuple[str, ...] = ()
    rejects: list[dict] = field(default_factory=list)
    stages: list[dict] = field(default_factory=list)
    total: int | None = None

    def __post_init__(self):
        n = {len(v) for v in self.columns.values()}
        if len(n) > 1:
            raise ValueError(f"enumerated columns differ in length: {sorted(n)}")
        if self.total is None:
            self.total = n.pop() if n else 0


@dataclass(frozen=True)
class FilterOutcome:
    """How far a candidate got: ``passed`` stages of the preset's filters, or a reject reason."""

    passed: int
    reject: str | None = None


@dataclass(frozen=True)
class CliOption:
    """One ``hodata convert`` option of a dataset source (the arguments of ``add_argument``)."""

    flag: str
    help: str
    type: object = str
    default: object = None
    choices: tuple | None = None

    def add_to(self, parser) -> None:
        kw = {"type": self.type, "default": self.default, "help": self.help}
        if self.choices:
            kw["choices"] = self.choices
        parser.add_argument(self.flag, **kw)


# DexYCB⁻ and FHB⁻ keep frames whose hand and grasped object are at most 1 cm apart.
DEFAULT_CONTACT_MM = 10.0
CONTACT_MM_OPTION = CliOption("--contact-mm", type=float, default=DEFAULT_CONTACT_MM,
                              help="DexYCB⁻ / FHB⁻ threshold: keep a frame when hand and object are at most this "
                                   "far apart (mm)")


def add_source_options(parser, sources) -> None:
    """Add every source's options once; a flag declared differently by two sources is an error
    of the code, not of the user."""
    seen: dict[str, CliOption] = {}
    for cls in sources:
        for opt in cls.cli_options():
            if opt.flag in seen:
                if seen[opt.flag] != opt:
                    raise TypeError(f"{opt.flag} is declared differently by two dataset sources")
                continue
            seen[opt.flag] = opt
            opt.add_to(parser)


def nearby_root(root: Path, is_root, limit: int = 400) -> Path | None:
    """The first of ``root``'s parent, its sub-folders and theirs (at most ``limit`` folders
    looked at, in name order) for which ``is_root`` holds: the root a user meant when they
    gave one a level too high or too low."""
    root = Path(root)

    def subdirs(p: Path):
        try:
            return sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))
        except OSError:
            return []

    candidates = [root.parent] if root.parent != root else []
    children = subdirs(root)
    candidates += children
    for c in children:
        candidates += subdirs(c)
        if len(candidates) > limit:
            break
    for c in candidates[:limit]:
        try:
            if c.resolve() != root.resolve() and is_root(c):
                return c
        except OSError:
            continue
    return None


class Source(ABC):
    name: ClassVar[str]
    description: ClassVar[str] = ""
    licence: ClassVar[str] = ""
    # Identifier columns of index.parquet and their arrow types ("string", "int64").
    id_columns: ClassVar[dict[str, str]]
    # Dataset-specific scalars of ``Sample.extra_meta`` that also go into index.parquet.
    index_columns: ClassVar[dict[str, str]] = {}
    PRESETS: ClassVar[dict[str, Preset]]
    Options: ClassVar[type[SourceOptions]] = SourceOptions
    extras_supported: ClassVar[tuple[str, ...]] = ()
    # Sources whose MANO parameters can be turned into hand vertices with the user's MANO files.
    mano_capable: ClassVar[bool] = False
    # How the object poses expect the meshes placed (hodata.objects.recentred): None = as in the file.
    object_recentre: ClassVar[str | None] = None

    def __init__(self, root: Path, options: SourceOptions | dict | None = None):
        self.root = Path(root)
        if not isinstance(options, SourceOptions):
            options = self.Options.from_dict(options)
        elif not isinstance(options, self.Options):
            raise TypeError(f"{self.name} takes {self.Options.__name__}, not {type(options).__name__}")
        self.options = options
        # What the source found in the tree that shapes the output (goes into the fingerprint).
        self.derived: dict = {}
        self.warnings: list[str] = []
        self._mano = None
        if not self.root.is_dir():
            raise self.not_a_tree("not a directory")
        if self.options.mano_dir:
            from hodata import mano

            if not self.mano_capable:
                raise UsageError(f"--mano-dir: {self.name} does not use MANO files")
            self._mano = mano.load_models(self.options.mano_dir)
            self.derived["mano_files"] = {s: m.source for s, m in self._mano.items()}

    @staticmethod
    def is_root(path: Path) -> bool:
        """Whether ``path`` looks like this dataset's root (what its first check tests); used to
        point a user whose --root is a level too high or too low at the folder that looks right."""
        return False

    def not_a_tree(self, what: str) -> UsageError:
        """The usage error for a --root that is not this dataset's tree, naming a nearby folder
        (the parent, a child or a grandchild) that looks like one."""
        near = nearby_root(self.root, type(self).is_root)
        hint = f"; {near} looks like one: --root {near}" if near else ""
        return UsageError(f"--root {self.root}: {what}{hint}")

    def mano_vertices(self, arrays: dict, convention: str, side: str):
        """Camera-frame MANO vertices of a sample's stored parameters, when ``--mano-dir`` was given."""
        if self._mano is None:
            return None
        from hodata import mano

        out = mano.sample_to_camera(arrays, convention, self._mano, side)
        return None if out is None else out[0]

    # --- command line ---------------------------------------------------------
    @classmethod
    def resolve_preset(cls, name: str) -> Preset:
        """The preset ``name`` names: exact, or the toolkits' spelling (``s0_train``, ``S0-Train``);
        a UsageError with the closest preset otherwise."""
        if isinstance(name, Preset):
            if cls.PRESETS.get(name.name) is not name:
                raise UsageError(f"--split {name.name}: not a {cls.name} preset")
            return name
        if name in cls.PRESETS:
            return cls.PRESETS[name]
        norm = str(name).strip().lower().replace("_", "-")
        if norm in cls.PRESETS:
            return cls.PRESETS[norm]
        from hodata.errors import unknown

        raise unknown("--split", name, cls.PRESETS) from None

    @classmethod
    def preset_tables(cls) -> dict[str, dict[str, Preset]]:
        """Presets per dataset release, for listing ({"": PRESETS} for a dataset with one)."""
        return {"": cls.PRESETS}

    def presets(self) -> dict[str, Preset]:
        """This source's presets (a source whose official sizes depend on its options, such as
        HO-3D's --version, overrides it)."""
        return self.PRESETS

    def preset(self, preset: Preset | str) -> Preset:
        """The preset of this source that ``preset`` names (see ``resolve_preset``)."""
        name = preset.name if isinstance(preset, Preset) else self.resolve_preset(preset).name
        if name not in self.presets():
            raise UsageError(f"--split {name}: not a {self.name} preset")
        return self.presets()[name]

    @property
    def dataset_version(self) -> str | None:
        """The dataset release this source reads, where a dataset has several (HO-3D v2 / v3):
        recorded in the manifest, and outputs of different releases are never mixed."""
        return None

    @property
    def optional_arrays(self) -> tuple[str, ...]:
        """The ``schema.OPTIONAL_ARRAY_FIELDS`` every sample of this source carries."""
        return ()

    def default_name(self, preset: Preset) -> str:
        """The shard name prefix (``--name``) when none is given."""
        version = f"-{self.dataset_version}" if self.dataset_version else ""
        return f"{self.name}{version}-{preset.name}"

    @classmethod
    def cli_options(cls) -> list["CliOption"]:
        """The dataset's own ``convert`` options, as data: the command line adds each flag once,
        and two sources that share a flag (DexYCB and FHB: ``--contact-mm``) must declare it
        the same way."""
        return []

    # --- planning -------------------------------------------------------------
    @abstractmethod
    def enumerate(self, preset: Preset) -> Candidates:
        """Ordered candidates of a preset (see ``Candidates``); sequence-level problems are
        rejects of the result, not exceptions."""

    def filter_stages(self, preset: Preset) -> list[dict]:
        """Name, parameters and definition of each filter stage of the preset (for the manifest)."""
        return [st.describe(self.options) for st in preset.filters]

    def filter_rows(self, preset: Preset, rows: list[dict], objects) -> list[FilterOutcome]:
        """Evaluate the preset's filters on plan rows (only called when it has filters)."""
        raise NotImplementedError

    @abstractmethod
    def object_paths(self, object_ids: set[str]) -> dict[str, Path]:
        """Model file of every object id."""

    # --- reading --------------------------------------------------------------
    @abstractmethod
    def read(self, row: dict, extras: tuple[str, ...] = ()) -> Sample:
        """One planned sample in the schema; SampleError when it cannot be converted."""

    def input_files(self, row: dict, extras: tuple[str, ...] = ()) -> list[Path]:
        """The per-sample files ``read(row, extras)`` will open (the shard writer asks the kernel
        to read them ahead while it works on earlier samples). Optional: none by default."""
        return []

    def make_sample(self, row: dict, image_path: Path, size: tuple[int, int], size_note: str, **fields) -> Sample:
        """``schema.make_sample`` for a planned row: the key, the dataset and the id columns come
        from the row, a schema violation names the image file it came with, and an image that
        is not ``size`` (width, height) is rejected with ``size_note`` saying what it should be."""
        try:
            sample = schema.make_sample(key=row["key"], dataset=self.name, ids={c: row[c] for c in self.id_columns},
                                        optional_arrays=self.optional_arrays, **fields)
        except SampleError as e:
            raise SampleError(f"{image_path}: {e}") from None
        if (sample.width, sample.height) != tuple(size):
            raise SampleError(f"{image_path}: image is {sample.width}x{sample.height}, {size_note}")
        return sample

    def fingerprint(self) -> dict:
        """What, besides root and preset, changes the output (goes into the plan check)."""
        return {"options": {**self.options.to_dict(), **_plain(self.derived)}}

    def manifest_extra(self, preset: Preset) -> dict:
        return {}
