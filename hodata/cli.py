"""``hodata`` command line: convert, verify, generate, demo.

Exit codes: 0 success; 1 the work ran but found problems (verify failures, --strict stop);
2 bad argument, path or tree (one line on stderr, no traceback).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import textwrap
from pathlib import Path

from hodata import __version__
from hodata.errors import UsageError
from hodata.remote import location


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs as written (examples keep their lines), and every option's
    default appended to its help unless the help already names it or there is none to name."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        # a flag that takes no value has no default worth printing (an --overwrite that stores
        # False into resume would read "default: True")
        if ("default" in text or d is None or d is False or d == [] or d is argparse.SUPPRESS
                or action.nargs == 0 or not (action.option_strings or action.nargs in ("?", "*"))):
            return text
        return text + " (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2 (argparse prints usage + message by default)
        if message.startswith("unrecognized arguments:"):
            import difflib

            def options(parser):
                for a in parser._actions:
                    yield from a.option_strings
                    for sub in (getattr(a, "choices", None) or {}).values() if isinstance(a, argparse._SubParsersAction) else ():
                        yield from options(sub)

            known = sorted(set(options(self)))
            for word in message.split(":", 1)[1].split():
                if word.startswith("--"):
                    close = difflib.get_close_matches(word.split("=")[0], known, n=1, cutoff=0.6)
                    if close:
                        message += f" (did you mean {close[0]}?)"
                        break
        raise UsageError(message)


def _partition(text: str) -> tuple[int, int]:
    try:
        k, n = text.split("/")
        return int(k), int(n)
    except ValueError:
        raise UsageError(f"--partition {text}: expected K/N, e.g. 0/4") from None


def _add_convert_args(p: argparse.ArgumentParser) -> None:
    from hodata.sources import SOURCES

    p.add_argument("--dataset", required=True, help=f"dataset source ({', '.join(sorted(SOURCES))})")
    p.add_argument("--root", required=True, type=Path, help="root of the dataset as downloaded")
    p.add_argument("--split", required=True, help="preset (see `hodata presets`)")
    p.add_argument("--out", required=True, type=location,
                   help="directory that receives shards, index and manifest, or an object-storage URL "
                        "(s3://bucket/prefix, gs://…): shards are staged locally and uploaded one by one")
    p.add_argument("--staging", type=Path, default=None,
                   help="with a URL --out: the local folder shards are written in before upload "
                        "(default: under ~/.cache/hodata/staging)")
    p.add_argument("--name", help="shard name prefix (default: <dataset>-<split>)")
    p.add_argument("--shard-size", type=int, default=1000, help="samples per shard (default 1000)")
    p.add_argument("--workers", type=int, default=max(1, min(os.cpu_count() or 1, 8)), help="local processes")
    p.add_argument("--partition", type=_partition, default=(0, 1), metavar="K/N",
                   help="convert only shards i with i %% N == K (job arrays share one --out)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", dest="resume", action="store_true", default=True,
                   help="skip completed shards (default)")
    g.add_argument("--overwrite", "--no-resume", dest="resume", action="store_false",
                   help="discard what --out holds and start again")
    p.add_argument("--dry-run", action="store_true", help="write only the plan (index.parquet), read no images")
    p.add_argument("--strict", action="store_true", help="stop at the first bad sample")
    p.add_argument("--allow-empty", action="store_true",
                   help="write an output even when the preset selects no sample of this tree (an error otherwise)")
    p.add_argument("--with", dest="extras", default="", help="extras, comma-separated: depth,seg")
    p.add_argument("--image-format", choices=("source", "jpg", "png"), default="source",
                   help="source (default) stores the file's bytes unchanged; jpg/png re-encode, e.g. to save space")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality of re-encoded images (default 95)")
    p.add_argument("--max-side", type=int, default=None,
                   help="downscale images whose longer side exceeds N pixels (K and 2D joints follow), e.g. 480 for FHB")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--mano-dir", type=Path, default=None,
                   help="folder with MANO_RIGHT.pkl / MANO_LEFT.pkl (or $HODATA_MANO_DIR): also store hand vertices "
                        "computed from the MANO parameters (dexycb, ho3d); needed for --contact-points verts")
    from hodata.sources.base import add_source_options

    add_source_options(p, SOURCES.values())


def cmd_convert(args) -> int:
    import dataclasses

    from hodata.conversion import ConvertOptions, StrictStop, convert
    from hodata.mano import given_mano_dir

    cls = _source_class(args.dataset)
    preset = cls.resolve_preset(args.split)
    options = cls.Options.from_args(args)
    mano_dir = given_mano_dir(args.mano_dir) if (args.mano_dir or cls.mano_capable) else None
    if mano_dir:
        options = dataclasses.replace(options, mano_dir=str(mano_dir))
    source = cls(args.root, options)
    preset = source.preset(preset)
    if args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    extras = tuple(sorted(e for e in args.extras.split(",") if e))
    remote_out = None
    out = args.out
    if isinstance(out, str):  # a URL: stage locally, upload shard by shard
        from hodata.conversion.remote_out import staging_dir

        remote_out, out = out, staging_dir(out, args.staging)
    from hodata.output import check_name

    opts = ConvertOptions(out=out, remote_out=remote_out, name=check_name(source.default_name(preset) if args.name is None else args.name),
                          shard_size=args.shard_size, workers=args.workers, partition=args.partition, resume=args.resume, strict=args.strict,
                          dry_run=args.dry_run, extras=extras, progress=not args.no_progress,
                          image_format=args.image_format, jpeg_quality=args.jpeg_quality, max_side=args.max_side,
                          allow_empty=args.allow_empty)
    for w in source.warnings:
        print(f"hodata: warning: {w}", file=sys.stderr)
    try:
        summary = convert(source, preset, opts)
    except StrictStop as e:
        print(f"hodata: stopped (--strict) at the first bad sample: {e}", file=sys.stderr)
        return 1
    print(summary["line"])
    return 0


def cmd_verify(args) -> int:
    from hodata.verify import verify

    report = verify(args.dir, decode_images=not args.no_decode, workers=args.workers,
                    progress=not args.no_progress)
    for line in report.lines():
        print(line)
    return 0 if report.ok else 1


def _source_class(name: str):
    from hodata.errors import unknown
    from hodata.sources import SOURCES

    if name not in SOURCES:
        raise unknown("--dataset", name, sorted(SOURCES))
    return SOURCES[name]


def cmd_presets(args) -> int:
    from hodata.sources import SOURCES

    if args.dataset:
        _source_class(args.dataset)
    for name, cls in sorted(SOURCES.items()):
        if args.dataset and name != args.dataset:
            continue
        if args.names:
            print("\n".join(cls.PRESETS))
            continue
        print(f"{name}: {cls.description}")
        for release, presets in cls.preset_tables().items():
            if release:
                print(f" --version {release}:")
            for p in presets.values():
                size = f"{p.official_size:,}" if p.official_size else "-"
                print(f"  {p.name:<14} {size:>9}  {p.description}")
    return 0


def cmd_generate(args) -> int:
    from hodata.synthetic import GENERATORS, generator

    if args.dataset not in GENERATORS:
        from hodata.errors import unknown

        raise unknown("generate", args.dataset, sorted(GENERATORS))
    print(generator(args.dataset).from_cli(args))
    return 0


def cmd_eval(args) -> int:
    from hodata.protocols import protocol

    return protocol(args.benchmark).run_cli(args)


def cmd_stats(args) -> int:
    from hodata.report import build_report

    if args.out is None:
        if not isinstance(args.dirs[0], Path):
            raise UsageError("stats: --out is required when the first output is a URL")
        args.out = args.dirs[0] / "report"
    doc = build_report(args.dirs, args.out, samples=args.samples, browse=args.browse,
                       command="hodata " + shlex.join(map(str, getattr(args, "argv", None) or [])))
    for o in doc["outputs"]:
        print(f"{o['label']}: {o['samples']:,} samples, {o['shards']['count']:,} shards")
    print(f"report: {Path(args.out) / 'report.html'} ({len(doc['plots'])} plots; numbers in stats.json)")
    return 0


def cmd_inspect(args) -> int:
    from hodata.visualize import inspect

    if args.key is None and args.index is None and not args.grid:
        raise UsageError("inspect needs --key KEY, --index I or --grid N")
    if isinstance(args.dir, Path) and not args.dir.is_dir():
        raise UsageError(f"{args.dir}: not a directory")
    print(inspect(args.dir, args.out, key=args.key, index=args.index, grid=args.grid, seed=args.seed))
    return 0


def cmd_browse(args) -> int:
    from hodata import browse

    for d in args.dirs:
        if isinstance(d, Path) and not d.is_dir():
            raise UsageError(f"{d}: not a directory")
    if args.serve == (args.out is not None):
        raise UsageError("browse needs one of --out SITE (a static site) or --serve (pages served from the shards)")
    if args.serve:
        browse.serve(args.dirs, port=args.port)
        return 0
    r = browse.build_site(args.dirs, args.out, samples=args.samples)
    print(f"[browse] {r['rows']} samples in the table, {r['views']} sample views: open {r['index']}")
    return 0


def cmd_card(args) -> int:
    from hodata.cards import fill_card

    print(fill_card(args.dir, template=args.template, dest=args.out))
    return 0


def cmd_pipeline(args) -> int:
    from hodata import pipeline

    overrides = {}
    for kv in args.set:
        k, sep, v = kv.partition("=")
        if not sep:
            raise UsageError(f"--set {kv}: expected VAR=VALUE")
        overrides[k] = v
    return pipeline.run(args.file, overrides, dry_run=args.dry_run, only=args.only or None)


def cmd_demo(args) -> int:
    from hodata.demo import run_demo

    return run_demo(Path(args.out), workers=args.workers)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hodata", description="Hand-object datasets as sharded WebDataset outputs")
    p.add_argument("--version", action="version", version=f"hodata {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    c = sub.add_parser("convert", help="convert a dataset preset into shards",
                       description="Convert one preset (official split or filtered subset) of a dataset tree into "
                       "WebDataset shards with index.parquet, manifest.json and a data card. Rerunning the same "
                       "command resumes a stopped conversion to the same bytes.",
                       epilog="examples:\n"
                       "  hodata generate dexycb --out /tmp/src          # a small tree in DexYCB's layout\n"
                       "  hodata convert --dataset dexycb --root /tmp/src --split s0-train --out /tmp/s0-train\n"
                       "  hodata convert --dataset dexycb --root DexYCB --split minus-train --out out/ --dry-run\n"
                       "  hodata convert --dataset obman --root obman --shapenet-root ShapeNetCore.v2 --split train "
                       "--out s3://bucket/obman-train\n"
                       "presets of every dataset: hodata presets")
    _add_convert_args(c)
    c.set_defaults(func=cmd_convert)
    v = sub.add_parser("verify", help="check every shard of an output against its manifest and the schema",
                       epilog="examples:\n  hodata verify /tmp/s0-train\n  hodata verify s3://bucket/obman-train "
                       "--workers 4 --no-decode\nexit 0: every check passed; 1: problems found (listed); 2: not an output")
    v.add_argument("dir", type=location, help="a hodata output: a folder or an object-storage URL")
    v.add_argument("--no-decode", action="store_true", help="skip decoding the images (checksums and arrays only)")
    v.add_argument("--workers", type=int, default=1, help="check shards in N processes")
    v.add_argument("--no-progress", action="store_true", help="no progress bar")
    v.set_defaults(func=cmd_verify)
    pr = sub.add_parser("presets", help="list the presets of every dataset with their official sizes")
    pr.add_argument("--dataset", help="only this dataset's presets")
    pr.add_argument("--names", action="store_true", help="only the preset names, one per line (for scripts)")
    pr.set_defaults(func=cmd_presets)
    from hodata.synthetic import GENERATORS, WRITES

    g = sub.add_parser("generate", help="write a small synthetic tree in a dataset's real layout",
                       description="Write a small synthetic tree in a dataset's real on-disk layout (real folder, "
                       "file and key names, small real images; no real data), to try hodata before downloading "
                       "anything. What each writes:\n" + "\n".join(
                           textwrap.fill(f"{name}: {WRITES[name]}", 96, initial_indent="  ", subsequent_indent="    ")
                           for name in GENERATORS),
                       epilog="examples:\n  hodata generate dexycb --out /tmp/src --frames 2\n"
                       "  hodata generate obman --out /tmp/src     # then: hodata convert --dataset obman "
                       "--root /tmp/src/obman --shapenet-root /tmp/src/ShapeNetCore.v2 --split train --out ...")
    g.add_argument("dataset", metavar="{" + ",".join(GENERATORS) + "}", help="which layout to write")
    g.add_argument("--out", required=True, type=Path, help="folder the tree is written in")
    g.add_argument("--subjects", type=int, nargs="+", default=[0], help="dexycb: subject indices 0-9")
    g.add_argument("--frames", type=int, default=1, help="frames per sequence (dexycb: 0 = the real counts)")
    g.add_argument("--meta-only", action="store_true", help="dexycb: no frame files (enough for --dry-run)")
    g.add_argument("--version", choices=("v2", "v3"), default="v2", help="ho3d: the release to imitate")
    g.add_argument("--seed", type=int, default=0, help="random seed of the generated values")
    g.set_defaults(func=cmd_generate)
    e = sub.add_parser("eval", help="official benchmark metrics: ho3d (challenge), dexycb (hand pose), oakink (HMR)",
                       epilog="examples:\n  hodata eval ho3d --pred pred.json --gt-xyz evaluation_xyz.json "
                       "--gt-verts evaluation_verts.json --out scores/\n"
                       "  hodata eval dexycb --results results.txt --split-dir /tmp/s0-test --out scores/\n"
                       "  hodata eval oakink --results oakink_results.npz --split-dir /tmp/sp2-test --out scores/")
    from hodata.protocols import PROTOCOLS

    e.add_argument("benchmark", choices=sorted(PROTOCOLS), help="which benchmark's protocol")
    e.add_argument("--pred", type=Path, help="ho3d: pred.json ([xyz_list, verts_list], OpenGL, HO-3D order, m)")
    e.add_argument("--gt-xyz", type=Path, help="ho3d: evaluation_xyz.json")
    e.add_argument("--gt-verts", type=Path, help="ho3d: evaluation_verts.json")
    e.add_argument("--version", choices=("v2", "v3"), default="v2",
                   help="ho3d: the challenge release (v2: 11,524 frames; v3: 20,137); never mix the two")
    e.add_argument("--frames", type=int, default=None, help="ho3d: expected frame count (default: the release's)")
    e.add_argument("--results", type=Path, help="dexycb: result file (index + 63 numbers in mm per line); oakink: "
                   ".npz of keys, joints3d and optionally hand_verts (metres, camera frame)")
    e.add_argument("--split-dir", type=location,
                   help="dexycb, oakink: the converted output of the evaluated split (s0-test, sp2-test, ...)")
    e.add_argument("--root-joint", type=int, default=9,
                   help="oakink: the joint the predictions are aligned on (9 middle MCP, 0 wrist)")
    e.add_argument("--out", type=Path, help="folder for scores.txt / scores.json (ho3d) or dexycb_hpe.json")
    e.set_defaults(func=cmd_eval)
    st = sub.add_parser("stats", help="statistics report (HTML, PNG plots, stats.json) of one or more outputs",
                        epilog="examples:\n  hodata stats /tmp/s0-train                 # -> /tmp/s0-train/report/\n"
                        "  hodata stats out/s0-train out/s0-test --out reports/s0")
    st.add_argument("dirs", nargs="+", type=location, help="one or more hodata outputs (compared side by side)")
    st.add_argument("--out", type=Path, default=None,
                    help="report folder (default: the first output's report/ folder; required for a URL)")
    st.add_argument("--samples", type=int, default=300,  # = hodata.report.numbers.DEFAULT_SAMPLES (a test checks)
                    help="samples read from each output's shards for the joint positions and the sample grid "
                    "(default 300; 0: the index and manifest only)")
    st.add_argument("--browse", default=None, metavar="SITE",
                    help="a `hodata browse` site of the same outputs (folder or URL): the report's counts link "
                    "to its table, filtered")
    st.set_defaults(func=cmd_stats)
    ins = sub.add_parser("inspect", help="draw a sample with its projected joints, object points and crop box",
                         epilog="examples:\n  hodata inspect /tmp/s0-train --index 0 --out sample.png\n"
                         "  hodata inspect /tmp/s0-train --grid 16 --out grid.png")
    ins.add_argument("dir", type=location, help="a hodata output")
    ins.add_argument("--key", help="the sample's key (index.parquet's key column)")
    ins.add_argument("--index", type=int, help="the sample's row in index.parquet")
    ins.add_argument("--grid", type=int, help="a grid of N random samples")
    ins.add_argument("--seed", type=int, default=0, help="which random samples --grid draws")
    ins.add_argument("--out", required=True, type=Path, help="picture file (.png)")
    ins.set_defaults(func=cmd_inspect)
    br = sub.add_parser("browse", help="an interactive sample browser: a static site, or served from the shards",
                        description="A sample table (filters, sort, paging; the view in the address) and sample "
                        "views (the image with joints, bones, hand vertices, object points, hand box and the "
                        "loader's crop; identifiers, tags and arrays). --out writes a static site that works "
                        "offline from file://; --serve reads every sample from its shard on demand.",
                        epilog="examples:\n  hodata browse /tmp/s0-train /tmp/minus-train --out site/   # open "
                        "site/index.html\n  hodata browse /tmp/s0-train --serve --port 8765")
    br.add_argument("dirs", nargs="+", type=location, help="hodata outputs (folders or object-storage URLs)")
    br.add_argument("--out", type=Path, help="write a static site into this folder")
    br.add_argument("--serve", action="store_true", help="serve the pages on 127.0.0.1 instead")
    br.add_argument("--port", type=int, default=8765, help="with --serve: the port (0 picks a free one)")
    br.add_argument("--samples", type=int, default=500,
                    help="with --out: sample views written, spread evenly over the table (every row stays listed)")
    br.set_defaults(func=cmd_browse)
    cd = sub.add_parser("card", help="write the dataset card with this output's generated counts block")
    cd.add_argument("dir", type=location, help="a hodata output")
    cd.add_argument("--template", type=Path, help="card template (default: data_cards/<dataset>.md)")
    cd.add_argument("--out", type=Path, help="destination (default: DIR/README.md)")
    cd.set_defaults(func=cmd_card)
    pl = sub.add_parser("pipeline", help="run a recipe of stages (convert, verify, stats, train, evaluate)",
                        description="Run a recipe's stages in order, skipping those whose done_when files exist. "
                        "Relative paths in a recipe resolve against the recipe's own folder (its stages run there), "
                        "so it means the same from anywhere; a value you give with --set to a variable under "
                        "'paths:' resolves against the folder you run from. ${HERE} is the recipe's folder, ${CWD} "
                        "yours.",
                        epilog="examples:\n  hodata pipeline run pipelines/dexycb_minus.yaml --set DEXYCB=/data/DexYCB "
                        "--dry-run\n  hodata pipeline run pipelines/train_obman.yaml --set RESNET18=resnet18-f37072fd.pth "
                        "--only train")
    pl.add_argument("action", choices=("run",), help="what to do with the recipe")
    pl.add_argument("file", type=Path, help="the recipe (YAML), e.g. pipelines/demo.yaml")
    pl.add_argument("--set", action="append", default=[], metavar="VAR=VALUE", help="override a recipe variable (a 'paths:' one: relative to the current folder)")
    pl.add_argument("--dry-run", action="store_true", help="print the stages and what would be skipped")
    pl.add_argument("--only", action="append", default=[], metavar="STAGE", help="run only the named stage(s)")
    pl.set_defaults(func=cmd_pipeline)
    d = sub.add_parser("demo", help="generate sample data, convert it, verify it, print the summary")
    d.add_argument("--out", default="demo_out", help="working directory (default ./demo_out)")
    d.add_argument("--workers", type=int, default=2, help="conversion worker processes")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        build_parser().print_help(sys.stderr)
        return 2
    try:
        args = build_parser().parse_args(argv)
        args.argv = argv  # the command line as given (a report records it)
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"hodata: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `hodata presets | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:
        from hodata.remote import RemoteError

        if not isinstance(e, RemoteError):
            raise
        print(f"hodata: error: {e}; check the location and the backend's credentials, then run the same command "
              "again (a conversion keeps its finished shards)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hodata: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
