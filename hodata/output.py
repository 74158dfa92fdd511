"""An output directory of ``hodata convert`` — the one module that knows its file names.

An output holds, for a conversion named ``<name>``:

| file | written by | content |
|---|---|---|
| ``<name>-NNNNNN.tar`` | the shard writer | the samples of shard NNNNNN |
| ``<name>-NNNNNN_stats.json`` | the shard writer, last | the shard's completion marker, rows and rejects |
| ``index.parquet`` | finalise | one row per written sample, plan order |
| ``rejects.jsonl`` | finalise | one line per rejected sample or skipped sequence |
| ``shardindex.json`` | finalise | the wids shard index |
| ``manifest.json`` | finalise, last | what the output is: dataset, preset, options, filters, counts, shards |
| ``objects.npz``, ``objects.json`` | planning | the object table and its provenance |
| ``_plan/`` | planning | the cached plan and its fingerprint (resume) |

Every other module reads an output through :class:`Output` (or names its files through the
constants here): the verifier, the report, pictures, cards, evaluation, the loader, the model's
evaluation and the benchmarks.
"""

from __future__ import annotations

import json
import os
import re
import weakref
from dataclasses import dataclass, field
from pathlib import Path

from hodata.errors import UsageError

MANIFEST = "manifest.json"
INDEX = "index.parquet"
REJECTS = "rejects.jsonl"
SHARDINDEX = "shardindex.json"
OBJECTS = "objects.npz"
OBJECTS_INFO = "objects.json"
PLAN_DIR = "_plan"
PLAN_TABLE = "plan.parquet"
PLAN_META = "plan.json"
# Files that other hodata commands add to an output (``hodata card``): never deleted by convert.
CARD = "README.md"
CROISSANT = "croissant.json"
FIXED_FILES = (MANIFEST, INDEX, REJECTS, SHARDINDEX, OBJECTS, OBJECTS_INFO)
OFFSET_TABLES_KEPT = 32  # shards whose member offsets an Output keeps (LRU)


# A shard name prefix is one plain file-name component: it is joined to the output folder, so a
# separator or a leading dot would write outside it (``--name ../victim``) or hide the shards.
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_name(name: str) -> str:
    """``name`` if it is a plain shard-name prefix, else UsageError naming the rule."""
    if not isinstance(name, str) or not PLAIN_NAME.fullmatch(name):
        raise UsageError(f"--name {name!r}: a shard name must be one plain file name of letters, digits, '.', '_' "
                         "and '-', starting with a letter or digit (at most 128 characters)")
    return name


def shard_name(name: str, i: int) -> str:
    return f"{check_name(name)}-{i:06d}.tar"


def shard_pattern(name: str, n: int) -> str | None:
    """The brace pattern of an output's ``n`` shards, as webdataset and wids take it
    (``name-{000000..000007}.tar``); the one name for one shard, None for none."""
    if n <= 0:
        return None
    if n == 1:
        return shard_name(name, 0)
    return f"{check_name(name)}-{{{0:06d}..{n - 1:06d}}}.tar"


def stats_name(name: str, i: int) -> str:
    return f"{check_name(name)}-{i:06d}_stats.json"


_SHARD_KEYS = {"name": str, "sha256": str, "bytes": int, "samples": int}


def manifest_problems(m) -> list[str]:
    """What is structurally wrong with a manifest (required keys and types, shard entries, shard
    names that are plain files of the output, counts that add up); [] when nothing. One check
    for ``hodata verify`` and ``Output.open`` (the loader), so neither opens ``../../x.tar`` or
    ``/dev/zero`` because a manifest names it."""
    if not isinstance(m, dict):
        return [f"manifest is a {type(m).__name__}, not a mapping"]
    out = []
    for k, t in (("schema_version", int), ("dataset", str), ("shards", list), ("counts", dict), ("num_shards", int),
                 ("extras", list)):
        if not isinstance(m.get(k), t) or isinstance(m.get(k), bool):
            out.append(f"manifest {k}: missing or not a {t.__name__}")
    if out:
        return out
    for i, sh in enumerate(m["shards"]):
        if not isinstance(sh, dict) or any(not isinstance(sh.get(k), t) for k, t in _SHARD_KEYS.items()):
            out.append(f"manifest shards[{i}]: needs {', '.join(_SHARD_KEYS)}")
        elif isinstance(sh["samples"], bool) or sh["samples"] < 0 or not sh["name"].endswith(".tar") \
                or not PLAIN_NAME.fullmatch(sh["name"]):
            out.append(f"manifest shards[{i}]: name {sh['name']!r} is not a file of this folder")
    if not isinstance(m["counts"].get("written"), int):
        out.append("manifest counts.written: missing")
    if out:
        return out
    if m["num_shards"] != len(m["shards"]):
        out.append(f"manifest num_shards {m['num_shards']} != {len(m['shards'])} shards listed")
    total = sum(s["samples"] for s in m["shards"])
    if total != m["counts"]["written"]:
        out.append(f"manifest: shards hold {total} samples, counts.written says {m['counts']['written']}")
    names = [s["name"] for s in m["shards"]]
    if len(set(names)) != len(names):
        out.append("manifest: a shard is listed twice")
    return out


# What the manifest records of the other fixed files (their sha256) and of its own content, so
# ``hodata verify`` notices an edited licence or filter, a doctored index column or an emptied
# rejects file. Not a signature: whoever edits a file can write its new digest too.
CHECKSUMMED_FILES = (INDEX, REJECTS, SHARDINDEX, OBJECTS, OBJECTS_INFO)
FILE_DIGESTS = "file_sha256"
MANIFEST_DIGEST = "manifest_sha256"


def manifest_digest(m: dict) -> str:
    """The sha256 of a manifest's content (canonical JSON of every key but ``MANIFEST_DIGEST``)."""
    import hashlib
    import json

    body = {k: v for k, v in m.items() if k != MANIFEST_DIGEST}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()).hexdigest()


def read_manifest(d) -> dict:
    """The manifest of output ``d`` (a folder or a URL) as a dict; UsageError naming the problem
    otherwise."""
    from hodata import remote

    if remote.is_url(d):
        path = remote.join(d, MANIFEST)
        try:
            text = remote.read_bytes(path).decode("utf-8", "replace")
        except FileNotFoundError:
            raise UsageError(f"{d}: no {MANIFEST} (not a converted hodata output, or the conversion is incomplete)") \
                from None
        except OSError as e:
            raise UsageError(f"{d}: {e}") from None
    else:
        d = remote.local_path(d)
        path = d / MANIFEST
        if not path.is_file():
            raise UsageError(f"{d}: no {MANIFEST} (not a converted hodata output, or the conversion is incomplete)")
        try:
            text = path.read_text()
        except OSError as e:
            raise UsageError(f"{path}: not readable ({e})") from None
    try:
        m = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise UsageError(f"{path}: not readable JSON ({type(e).__name__})") from None
    if not isinstance(m, dict):
        raise UsageError(f"{path}: not a manifest (a {type(m).__name__})")
    return m


@dataclass
class Output:
    """A converted output: its manifest, shard list, index, object table and samples by key.
    ``dir`` is a local folder or, for an output on object storage, its URL (a ``str``): then the
    small files are fetched once into a private folder and shards through the shard cache."""

    dir: Path | str
    manifest: dict
    _objects: object = field(default=None, repr=False)
    _keys: dict | None = field(default=None, repr=False)
    _offsets: dict = field(default_factory=dict, repr=False)
    # (process id, {shard file: open descriptor}) for the shards in ``_offsets``: a sample read by
    # offset is then one pread, not an open, seek, read and close (measured 14 µs against 35–43 µs
    # a sample). Descriptors belong to the process that opened them; another process (a spawned
    # worker, which gets a pickled copy) opens its own.
    _descriptors: tuple = field(default=(0, None), repr=False)
    cache: object = field(default=None, repr=False)  # hodata.remote.ShardCache of a remote output
    _files: dict = field(default_factory=dict, repr=False)   # remote output: name -> fetched local copy
    _folder: Path | None = field(default=None, repr=False)   # where those copies are
    # shard name -> its file: for a remote output the cached copy, for a local one its path
    _shard_paths: dict = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, d, *, require_shards: bool = True, cache=None) -> "Output":
        """Open output ``d``; with ``require_shards`` a dry-run plan or an output without samples
        is a UsageError (the loader needs samples; the report does not). ``cache``: the
        ``ShardCache`` of a remote output (default: the user's cache folder)."""
        from hodata import remote, schema

        m = read_manifest(d)
        d = d.rstrip("/") if remote.is_url(d) else remote.local_path(d)
        if m.get("schema_version") != schema.SCHEMA_VERSION:
            raise UsageError(f"{d}: schema version {m.get('schema_version')} but this hodata reads "
                             f"{schema.SCHEMA_VERSION}; convert again with this version")
        if require_shards:
            if m.get("dry_run"):
                raise UsageError(f"{d}: a --dry-run plan has no shards")
            problems = manifest_problems(m)
            if problems:
                raise UsageError(f"{d}: {problems[0]} (hodata verify {d} lists every problem)")
            if not any(s.get("samples", 0) > 0 for s in m.get("shards", [])):
                raise UsageError(f"{d}: no samples")
        if remote.is_url(d) and cache is None:
            cache = remote.ShardCache()
        elif cache is False:  # stream remote shards sequentially (train mode), keep nothing on disk
            cache = None
        return cls(d, m, cache=cache)

    @property
    def is_remote(self) -> bool:
        return isinstance(self.dir, str)

    def file(self, name: str) -> Path:
        """A local path of the output's file ``name`` (fetched once for a remote output; a
        missing remote file gives a path that does not exist)."""
        if not self.is_remote:
            return self.dir / name
        if name not in self._files:
            from hodata import remote
            from hodata.files import private_temp_dir

            if self._folder is None:
                self._folder = private_temp_dir("hodata-remote-")
            dest = self._folder / name
            try:
                remote.download(remote.join(self.dir, name), dest)
            except FileNotFoundError:
                pass
            self._files[name] = dest
        return self._files[name]

    def shard_source(self, shard):
        """What ``tario.iter_tar_samples`` reads for a shard: its local file, or — for a remote
        output without a cache — a function opening a sequential stream of it."""
        if self.is_remote and self.cache is None:
            from hodata import remote

            url = remote.join(self.dir, str(shard).rstrip("/").rsplit("/", 1)[-1])
            return lambda: remote.open_stream(url)
        return self.shard_file(shard)

    def shard_file(self, shard) -> Path:
        """The local file of a shard (a name, or an entry of ``shards``): a remote shard is
        fetched through the cache, under a name that includes its sha256, so a re-converted
        output never reads a stale copy."""
        if not self.is_remote:
            local = self._shard_paths.get(shard)
            if local is None:  # built once a shard: a Path join costs ~5 µs, a by-offset read ~14
                local = self._shard_paths[shard] = self.dir / str(shard).rstrip("/").rsplit("/", 1)[-1]
            return local
        name = str(shard).rstrip("/").rsplit("/", 1)[-1]
        if self.cache is None:
            from hodata import remote

            self.cache = remote.ShardCache()  # random access needs a local copy
        known = self._shard_paths.get(name)
        if known is not None and known.is_file():  # fetched by this process and not evicted since
            return known
        from hodata import remote

        sha = next((s.get("sha256", "") for s in self.manifest.get("shards", []) if s["name"] == name), "")
        path = self._shard_paths[name] = self.cache.fetch(remote.join(self.dir, name), sha)
        return path

    # --- paths -----------------------------------------------------------------------
    @property
    def index_path(self) -> Path:
        return self.file(INDEX)

    @property
    def rejects_path(self) -> Path:
        return self.file(REJECTS)

    @property
    def objects_path(self) -> Path:
        return self.file(OBJECTS)

    @property
    def dataset(self) -> str:
        return self.manifest.get("dataset", "")

    @property
    def preset(self) -> str:
        return self.manifest.get("preset", "")

    # --- contents ----------------------------------------------------------------------
    @property
    def shards(self) -> list[tuple[Path | str, int]]:
        """(path or URL, samples) of every shard that holds samples, in order; ``shard_file``
        gives the local file to read."""
        from hodata import remote

        where = (lambda n: remote.join(self.dir, n)) if self.is_remote else (lambda n: self.dir / n)
        return [(where(s["name"]), int(s["samples"])) for s in self.manifest.get("shards", []) if s["samples"] > 0]

    @property
    def size(self) -> int:
        return sum(n for _, n in self.shards)

    def index(self, columns=None):
        """``index.parquet`` as a pyarrow Table (only ``columns`` when given)."""
        import pyarrow.parquet as pq

        if not self.index_path.is_file():
            raise UsageError(f"{self.dir}: no {INDEX}")
        try:
            table = pq.read_table(self.index_path, columns=columns)
        except Exception as e:  # noqa: BLE001 - ArrowInvalid (garbage, a column gone), OSError: one line
            raise UsageError(f"{self.dir}/{INDEX}: unreadable ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                             "run hodata verify") from None
        if table.num_rows != self.size and not self.manifest.get("dry_run"):
            raise UsageError(f"{self.dir}/{INDEX}: {table.num_rows} rows, the shards hold {self.size} samples; "
                             "run hodata verify")
        return table

    def objects(self):
        """The object table (``hodata.objects.ObjectTable``), or None when the output has none."""
        if self._objects is None and self.objects_path.is_file():
            from hodata.objects import ObjectTable

            self._objects = ObjectTable.load(self.objects_path, self.file(OBJECTS_INFO))
        return self._objects

    def rejects(self) -> list[dict]:
        if not self.rejects_path.is_file():
            return []
        return [json.loads(line) for line in self.rejects_path.read_text().splitlines() if line.strip()]

    # --- samples by key ----------------------------------------------------------------
    def shard_of(self, key: str) -> str:
        """The name of the shard that holds ``key``."""
        if self._keys is None:
            rows = self.index(["key", "shard"]).to_pylist()
            self._keys = {r["key"]: r["shard"] for r in rows}
        if key not in self._keys:
            raise UsageError(f"{key}: not in the index of {self.dir}")
        return self._keys[key]

    def member_offsets(self, shard) -> dict:
        """key -> {field: (offset, size)} of a shard (kept for the last ``OFFSET_TABLES_KEPT`` shards read)."""
        return self._shard_offsets(shard)[1]

    def _shard_offsets(self, shard) -> tuple[Path, dict]:
        from hodata import tario

        path = self.shard_file(shard)
        table = self._offsets.pop(path, None)  # least recently used first: epoch sampling reads a
        if table is None:                      # block's shards (a few dozen at most) in turn
            if len(self._offsets) >= OFFSET_TABLES_KEPT:
                gone = next(iter(self._offsets))
                self._offsets.pop(gone)
                self._close_descriptor(gone)
            table = tario.sample_offsets(path)
        self._offsets[path] = table
        return path, table

    def _descriptor(self, path: Path) -> int:
        """An open descriptor of a shard file in ``_offsets``, this process's own."""
        pid, fds = self._descriptors
        if pid != os.getpid():  # none yet, or another process's (the default's pid 0 is no process)
            fds = {}
            self._descriptors = (os.getpid(), fds)
            # an Output dropped while shards are open (visualize opens one per sample read)
            # closes them, not only those its offset table evicts
            weakref.finalize(self, _close_all, fds)
        fd = fds.get(path)
        if fd is None:
            fd = fds[path] = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        return fd

    def _close_descriptor(self, path: Path) -> None:
        pid, fds = self._descriptors
        if pid == os.getpid() and fds and path in fds:
            os.close(fds.pop(path))

    def fields(self, key: str, shard=None) -> dict[str, bytes]:
        """The raw members of one sample ({field: bytes}), read by offset."""
        from hodata import tario

        shard = shard or self.shard_of(key)
        path, table = self._shard_offsets(shard)
        members = table.get(key)
        if members is None:
            raise UsageError(f"{key}: listed in the index but not readable in {Path(str(shard)).name} "
                             "(damaged shard?)")
        return tario.read_members(path, members, self._descriptor(path))

    def sample(self, key: str):
        """One decoded sample (``hodata.schema.Sample``)."""
        from hodata import schema

        return schema.decode(self.fields(key))


def _close_all(fds: dict) -> None:
    """Close an ``Output``'s shard descriptors (its finalizer)."""
    for fd in fds.values():
        try:
            os.close(fd)
        except OSError:
            pass
    fds.clear()
