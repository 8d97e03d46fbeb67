#!/usr/bin/env bash
# The main job on the shipped models (README "Set up and run"):
#   1. a fresh venv with the edge runtime only (numpy, onnxruntime, soundfile,
#      sounddevice; no torch), shipped models included;
#   2. artoo-tx writes "<STOP> go" to a WAV and artoo-rx decodes it (JSON lines);
#   3. three messages with gaps, buried in white noise at 5 dB SNR, decoded.
# Needs python3 with venv; on Debian as root it installs libportaudio2/libsndfile1.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
VENV=$(realpath -m "${ARTOO_VENV:-.venv-edge}")
OUT=${ARTOO_DEMO_DIR:-/tmp/artoo-demo}
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  for p in libportaudio2 libsndfile1; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" \
      || { apt-get update -qq; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$p" >/dev/null; }
  done
fi
[ -f models/artoo.json ] || { echo "quickstart: models/artoo.json is missing (run artoo-export)" >&2; exit 1; }

echo "== 1. venv $VENV with the edge runtime only"
"$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q "$ROOT"
if "$VENV/bin/python" -c "import torch" 2>/dev/null; then echo "quickstart: torch leaked into the edge venv" >&2; exit 1; fi
mkdir -p "$OUT" && cd "$OUT"   # outside the checkout: the installed package and models are used
unset ARTOO_MODELS

echo "== 2. artoo-tx --out m.wav \"<STOP> go\"  ->  artoo-rx --input m.wav --json"
"$VENV/bin/artoo-tx" --out m.wav "<STOP> go"
"$VENV/bin/artoo-rx" --input m.wav --json | tee rx1.jsonl
grep -q '"text": "<STOP> go", .*"valid": true' rx1.jsonl || { echo "quickstart: round trip FAILED" >&2; exit 1; }

echo "== 3. three messages in white noise at 5 dB"
"$VENV/bin/artoo-tx" --gap 1.0 --out stream.wav "<GOTO> bay 3" "<GRAB> box" "battery at 42, <CHARGE> soon"
"$VENV/bin/python" - <<'PYEOF'
import numpy as np, soundfile as sf
x, sr = sf.read("stream.wav", dtype="float32")
frames = x[: len(x) // 320 * 320].reshape(-1, 320)
p = (frames ** 2).mean(1)
active = p[p > p.max() * 1e-3].mean()            # active-signal power
noise = np.random.default_rng(0).standard_normal(len(x)).astype(np.float32)
y = x + noise * np.sqrt(active / 10 ** (5 / 10))
sf.write("stream_5dB.wav", y / max(1.0, np.abs(y).max()), sr, subtype="PCM_16")
PYEOF
"$VENV/bin/artoo-rx" --input stream_5dB.wav
echo "== done: files in $OUT"
