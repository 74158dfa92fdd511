# Sourced by demo.sh and test.sh: create .venv if needed, activate it, install torch (pinned to the
# local CPU build: an unpinned torch would pull a multi-GB CUDA build) and the project with the
# extras named in HODATA_EXTRAS. One line per step, so minutes of set-up are never silent.
say() { echo "[set-up] $*" >&2; }
if [ ! -x .venv/bin/python ]; then say "creating the virtual environment .venv"; fi
python3 -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  say "torch 2.13.0 already installed"
else
  say "installing torch 2.13.0 (the CPU build; about a minute)"
  python -m pip install -q torch==2.13.0
fi
say "installing hodata with extras [${HODATA_EXTRAS}] (builds the JPEG region decoder where libjpeg's headers exist)"
python -m pip install -q -e ".[${HODATA_EXTRAS}]"
say "ready: $(python -c 'import hodata, sys; print("hodata", hodata.__version__, "on Python", sys.version.split()[0])')"
