"""What runs without the training extras (no torch) and how progress is reported."""


def test_convert_verify_stats_work_without_torch(tmp_path):
    import subprocess
    import sys

    from hodata.synthetic import ho3d

    ho3d.generate(tmp_path / "HO3D", frames_per_sequence=1)
    code = ("import sys; sys.modules['torch'] = None  # importing torch now fails\n"
            "from hodata.cli import main\n"
            f"r = tmp = {str(tmp_path)!r}\n"
            "codes = [main(['convert', '--dataset', 'ho3d', '--root', r + '/HO3D', '--split', 'train', '--out', r + '/o',"
            " '--no-progress', '--workers', '1']), main(['verify', r + '/o']), main(['stats', r + '/o', '--out', r + '/rep'])]\n"
            # the crop geometry needs no torch either: crop one converted sample
            "from hodata.output import Output; from hodata.crops import process; import numpy as np\n"
            "o = Output.open(r + '/o'); k = o.index(['key']).column('key')[0].as_py()\n"
            "class C: crop_size, crop_scale, color_jitter, flip_left, object_points, reduced_decode, region_decode = 64, 2.2, (), False, 8, True, True\n"
            "x = process(o.sample(k), o.objects(), C, None, np.random.default_rng(0))\n"
            "codes.append(0 if x['image'].shape == (3, 64, 64) else 1)\n"
            "sys.exit(max(codes))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "rep" / "report.html").is_file()


def test_progress_is_plain_lines_when_not_a_terminal():
    import io

    from hodata.progress import _Lines, progress

    buf = io.StringIO()  # not a TTY
    bar = progress(10, "convert x", "sample", file=buf)
    assert isinstance(bar, _Lines)
    bar.every = 0.0
    for _ in range(3):
        bar.update(2)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert lines and "\r" not in buf.getvalue() and lines[0].startswith("convert x: 2/10 samples (20 %)")
    quiet = io.StringIO()
    progress(10, "x", file=quiet, enabled=False).update(5)
    assert quiet.getvalue() == ""


def test_every_argument_is_documented_with_its_default():
    """Each subcommand's options and positionals carry help text; every option whose default is a
    value shows it in --help (the help formatter appends it); each subcommand but presets has
    examples."""
    import argparse

    from hodata.cli import build_parser

    p = build_parser()
    subs = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices
    for name, sp in subs.items():
        text = sp.format_help()
        for a in sp._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"{name} {a.dest}: no help"
            shown = sp._get_formatter()._get_help_string(a)
            if a.option_strings and a.nargs != 0 and a.default not in (None, False, [], argparse.SUPPRESS):
                assert "default" in shown, f"{name} {a.dest}"
            if a.nargs == 0 and "(default" in shown:  # a flag's "default" is the other flag's, e.g. --overwrite
                assert a.default is True and "(default)" in shown and "%(default)s" not in shown, f"{name} {a.dest}"
        assert name == "presets" or "examples:" in text or name in ("card", "demo"), name
    gen = subs["generate"].format_help()
    from hodata.synthetic import GENERATORS

    assert all(f"  {d}: " in gen for d in GENERATORS)
    assert "(default: 1)" in " ".join(subs["generate"].format_help().split())  # --frames


def test_stats_writes_into_the_output_by_default(tmp_path):
    from helpers import run_hodata
    from hodata.synthetic import ho3d

    ho3d.generate(tmp_path / "HO3D", frames_per_sequence=1)
    run_hodata("convert", "--dataset", "ho3d", "--root", tmp_path / "HO3D", "--split", "train", "--out",
               tmp_path / "o", "--no-progress", "--workers", "1", check=0)
    p = run_hodata("stats", tmp_path / "o", check=0)
    assert (tmp_path / "o" / "report" / "report.html").is_file() and "o/report/report.html" in p.stdout
    p = run_hodata("stats", "s3://bucket/x", check=2)
    assert "--out is required" in p.stderr


def test_the_readme_first_lines_run_as_written(tmp_path):
    """The README's "Six lines", run as a new user types them (with /tmp/ moved into a private
    folder; the last line needs a real DexYCB tree): each exits 0, and they leave the report, the
    browser site with its links, and a loader batch of 4."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("## Six lines", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    lines = [ln for ln in block.strip().splitlines() if "$DEX_YCB_DIR" not in ln]
    assert len(lines) == 5, lines
    env = {**os.environ, "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"]])}
    out = []
    for line in lines:
        cmd = re.sub(r"\s+#.*$", "", line).replace("/tmp/", f"{tmp_path}/")
        cmd = re.sub(r"^python ", f"{sys.executable} ", cmd)
        p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, env=env, cwd=tmp_path)
        assert p.returncode == 0, (cmd, p.stderr[-2000:])
        out.append(p.stdout)
    assert (tmp_path / "s0-val" / "report" / "report.html").is_file() and (tmp_path / "site" / "index.html").is_file()
    assert "index.html#" in (tmp_path / "s0-val" / "report" / "report.html").read_text()  # linked to the site
    assert "torch.Size([4, 21, 3])" in out[-1]
