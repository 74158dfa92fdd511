"""One way to read YAML in hodata: plain data only, no aliases, bounded size.

Recipes, training configs and dataset files (DexYCB's ``meta.yml``) are files people share. The
safe loader already refuses tags that build objects, but not aliases: a few hundred bytes of
nested anchors (``a: &a [x, x, ...]``, ``b: &b [*a, *a, ...]``, ...) expand to billions of
nodes when anything walks the result — a recipe's variable substitution, the config check, a
``json.dumps``. None of hodata's files needs an alias, so a document with one is refused, and so
is one larger than ``MAX_BYTES``.
"""

from __future__ import annotations

import yaml

MAX_BYTES = 8 << 20  # 8 MiB: recipes and configs are a few KB; DexYCB's meta.yml far less
# libyaml when PyYAML has it (the same objects, parsed several times faster).
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class YamlRefused(ValueError):
    """The document is not plain YAML hodata accepts (alias, anchor or size); the message names why."""


def loads(text: str | bytes, where: str = "YAML document"):
    """Parse ``text`` with the safe loader, refusing anchors/aliases and documents over MAX_BYTES.

    Raises YamlRefused (a ValueError) for those and yaml.YAMLError for malformed YAML."""
    if len(text) > MAX_BYTES:
        raise YamlRefused(f"{where}: {len(text)} bytes, over the {MAX_BYTES >> 20} MiB limit for YAML files")
    # An alias needs a '*' and an anchor a '&': only documents with either are scanned event by
    # event (the scan is in libyaml; most files skip it).
    probe = text if isinstance(text, str) else text.decode("utf-8", "replace")
    if "*" in probe or "&" in probe:
        for ev in yaml.parse(text, Loader=_LOADER):
            if isinstance(ev, yaml.AliasEvent) or getattr(ev, "anchor", None):
                mark = ev.start_mark
                raise YamlRefused(f"{where}: YAML anchors and aliases are not accepted (line {mark.line + 1}): "
                                  "write the values out")
    return yaml.load(text, Loader=_LOADER)  # noqa: S506 - a safe loader
