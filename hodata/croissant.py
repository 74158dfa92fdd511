"""A conservative Croissant (JSON-LD, mlcommons.org/croissant/1.0) description of an output:
a FileObject per shard (sha256 from the manifest), the index and manifest files, and a
RecordSet over ``index.parquet`` (keys, shard, identifier columns, flags and scalars).
Reading the ``.npy`` members inside the tars through Croissant is not described: whether
mlcroissant can decode array members of a tar is unverified."""

from __future__ import annotations

import json
from pathlib import Path

from hodata.files import sha256_file

CONTEXT = {
    "@language": "en", "@vocab": "https://schema.org/", "sc": "https://schema.org/",
    "cr": "http://mlcommons.org/croissant/", "rai": "http://mlcommons.org/croissant/RAI/",
    "dct": "http://purl.org/dc/terms/",
    "citeAs": "cr:citeAs", "column": "cr:column", "conformsTo": "dct:conformsTo",
    "data": {"@id": "cr:data", "@type": "@json"}, "dataType": {"@id": "cr:dataType", "@type": "@vocab"},
    "examples": {"@id": "cr:examples", "@type": "@json"}, "extract": "cr:extract", "field": "cr:field",
    "fileProperty": "cr:fileProperty", "fileObject": "cr:fileObject", "fileSet": "cr:fileSet", "format": "cr:format",
    "includes": "cr:includes", "isLiveDataset": "cr:isLiveDataset", "jsonPath": "cr:jsonPath", "key": "cr:key",
    "md5": "cr:md5", "parentField": "cr:parentField", "path": "cr:path", "recordSet": "cr:recordSet",
    "references": "cr:references", "regex": "cr:regex", "repeated": "cr:repeated", "replace": "cr:replace",
    "separator": "cr:separator", "source": "cr:source", "subField": "cr:subField", "transform": "cr:transform",
    "samplingRate": "cr:samplingRate", "equivalentProperty": "cr:equivalentProperty",
}
_TYPES = {"string": "sc:Text", "int64": "sc:Integer", "int32": "sc:Integer", "int16": "sc:Integer",
          "float32": "sc:Float", "float64": "sc:Float", "bool": "sc:Boolean"}
CITATIONS = {
    "dexycb": "Chao et al., DexYCB: A Benchmark for Capturing Hand Grasping of Objects, CVPR 2021",
    "ho3d": "Hampali et al., HOnnotate: A method for 3D Annotation of Hand and Object Poses, CVPR 2020",
    "obman": "Hasson et al., Learning joint reconstruction of hands and manipulated objects, CVPR 2019",
    "fhb": "Garcia-Hernando et al., First-Person Hand Action Benchmark with RGB-D Videos and 3D Hand Pose "
           "Annotations, CVPR 2018",
}
# The year each source dataset was published (its paper's conference), not the conversion's date:
# converting again must give the same description.
PUBLISHED = {"dexycb": "2021", "ho3d": "2020", "obman": "2019", "fhb": "2018"}
LICENCE_URLS = {"dexycb": "https://dex-ycb.github.io/", "ho3d": "https://github.com/shreyashampali/ho3d",
                "obman": "https://www.di.ens.fr/willow/research/obman/data/",
                "fhb": "https://guiggh.github.io/publications/first-person-hands/"}


def describe(out_dir) -> dict:
    import pyarrow.parquet as pq

    from hodata import __version__, schema

    from hodata.output import INDEX, MANIFEST, Output

    o = Output.open(out_dir, require_shards=False)
    m = o.manifest
    name = m.get("name") or f"{m['dataset']}-{m['preset']}"
    files = [{"@type": "cr:FileObject", "@id": s["name"], "name": s["name"], "contentUrl": s["name"],
              "encodingFormat": "application/x-tar", "contentSize": f"{s['bytes']} B", "sha256": s["sha256"]}
             for s in m["shards"]]
    for fname, fmt in ((INDEX, "application/x-parquet"), (MANIFEST, "application/json")):
        p = o.file(fname)
        files.append({"@type": "cr:FileObject", "@id": fname, "name": fname, "contentUrl": fname,
                      "encodingFormat": fmt, "contentSize": f"{p.stat().st_size} B", "sha256": sha256_file(p)})
    # The conversion's date: when its manifest was written (a local output; a bucket's objects
    # carry no portable date).
    converted = None
    if not o.is_remote:
        import datetime

        stamp = (Path(o.dir) / MANIFEST).stat().st_mtime
        converted = datetime.datetime.fromtimestamp(stamp, datetime.timezone.utc).date().isoformat()
    # What the tars hold, member by member (one FileSet per kind of member, inside every shard).
    shards = [{"@id": s["name"]} for s in m["shards"]]
    index = pq.read_table(o.file(INDEX), columns=["image_format"]) if "image_format" in pq.read_schema(
        o.file(INDEX)).names else None
    formats = sorted(set(index.column("image_format").to_pylist())) if index is not None else ["jpg", "png"]
    members = [(f"images-{fmt}" if len(formats) > 1 else "images", f"*.rgb.{fmt}",
                "image/jpeg" if fmt == "jpg" else "image/png",
                "the sample's colour image (source bytes, or re-encoded as the manifest's images say)")
               for fmt in formats]
    members += [("meta", "*.meta.json", "application/json", "identifiers, side, object, image size, flags"),
               ("arrays", "*.npy", "application/x-npy", "float32 arrays of the schema (NaN = missing)")]
    if m.get("extras"):
        members.append(("extras", "*.png", "image/png", "optional extras: " + ", ".join(m["extras"])))
    if shards:
        files += [{"@type": "cr:FileSet", "@id": f"shard-{k}", "name": f"shard-{k}", "description": d,
                   "containedIn": shards, "encodingFormat": fmt, "includes": pat} for k, pat, fmt, d in members]
    arrow = pq.read_schema(o.file(INDEX))
    fields = []
    for col in arrow.names:
        t = str(arrow.field(col).type)
        t = {"large_string": "string", "double": "float64", "float": "float32"}.get(t, t)
        fields.append({"@type": "cr:Field", "@id": f"samples/{col}", "name": col, "dataType": _TYPES.get(t, "sc:Text"),
                       "source": {"fileObject": {"@id": INDEX}, "extract": {"column": col}}})
    return {
        "@context": CONTEXT, "@type": "sc:Dataset", "conformsTo": "http://mlcommons.org/croissant/1.0",
        "name": name,
        "description": f"{m.get('preset_description', '')} — converted by hodata {__version__} "
                       f"(schema v{schema.SCHEMA_VERSION}); local use only: {m.get('licence', '')}",
        "license": LICENCE_URLS.get(m["dataset"], "https://example.invalid/see-manifest"),
        # where the output lives when it is shared storage; else the source dataset's page (never a
        # path of this machine, which would be wrong on any other)
        "url": o.dir if o.is_remote else LICENCE_URLS.get(m["dataset"], "https://example.invalid/see-manifest"),
        "version": __version__,
        "citeAs": CITATIONS.get(m["dataset"], ""),
        "creator": {"@type": "sc:Organization", "name": "hodata (conversion of the original dataset)"},
        "datePublished": PUBLISHED.get(m["dataset"], ""),
        **({"dateModified": converted} if converted else {}), "keywords": ["hand-object", "3D hand pose", "webdataset", m["dataset"]],
        "distribution": files,
        "recordSet": [{"@type": "cr:RecordSet", "@id": "samples", "name": "samples",
                       "description": "one record per sample of index.parquet (in shard order)",
                       "key": {"@id": "samples/key"}, "field": fields}],
    }


def write(out_dir, dest=None) -> Path:
    from hodata.output import CROISSANT

    dest = Path(dest) if dest else Path(out_dir) / CROISSANT
    dest.write_text(json.dumps(describe(out_dir), indent=1) + "\n")
    return dest
