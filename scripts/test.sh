#!/usr/bin/env bash
# The test command (README "Run the tests"; .ci/run calls exactly this).
# On a fresh Debian machine as root it installs everything the tests need:
# apt packages, torch (pinned CPU build), the project with its extras, the
# peer systems (GGWave, espeak-ng + Whisper tiny.en), and a headless PulseAudio
# loopback for the live transmit/receive test. Then it runs pytest and the
# deploy/ checks.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PYTHON:-python3}
export DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
t0=$(date +%s)
say() { echo "[test.sh +$(( $(date +%s) - t0 ))s] $*"; }

if [ "$(id -u)" -eq 0 ]; then
  pkgs=(libportaudio2 libsndfile1 espeak-ng shellcheck g++)
  missing=()
  for p in "${pkgs[@]}"; do dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p"); done
  if [ ${#missing[@]} -gt 0 ]; then
    say "apt-get install ${missing[*]}"
    apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
fi

say "pip install torch==2.13.0 (CPU) and the project with [train,test]"
"$PY" -m pip install -q "torch==2.13.0"
"$PY" -m pip install -q -e ".[train,test]"
say "peer systems for artoo-eval"
PYTHON="$PY" bash exporter/baselines/setup.sh

loopback=0
if [ "$(id -u)" -eq 0 ]; then
  say "headless PulseAudio loopback"
  if bash tests/audio_loopback/setup.sh; then loopback=1; else say "WARNING: loopback setup failed; live tests will skip"; fi
fi
cleanup() { [ "$loopback" = 1 ] && bash tests/audio_loopback/teardown.sh >/dev/null 2>&1 || true; }
trap cleanup EXIT

say "pytest"
"$PY" -m pytest -q -m "not slow" -p no:cacheprovider "$@"
say "deploy/ checks"
bash deploy/check.sh
say "done"
