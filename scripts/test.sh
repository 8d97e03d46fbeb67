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

# The edge runtime on Raspberry Pi OS's userland (Debian bookworm arm64) under
# qemu-user (deploy/README.md, "Testing on arm64"): 6-10 min, plus 5-10 min
# the first time, to build the cached root. Exit 77 means this machine cannot
# run it (not root, no binfmt_misc, no mirror): a loud warning, not a CI
# failure. Any other failure fails CI. ARTOO_SKIP_ARM64=1 skips it on purpose.
if [ "${ARTOO_SKIP_ARM64:-0}" = 1 ]; then
  say "WARNING: ARTOO_SKIP_ARM64=1: deploy/check-arm64.sh NOT run; the edge runtime was NOT tested on arm64"
else
  say "deploy/check-arm64.sh (arm64 under qemu)"
  arm64_log=$(mktemp)
  rc=0
  bash deploy/check-arm64.sh 2>&1 | tee "$arm64_log" || rc=$?
  reason=$(sed -n 's/^WARNING: reason: //p' "$arm64_log" | tail -n 1)
  rm -f "$arm64_log"
  if [ "$rc" = 77 ]; then
    say "WARNING: ######################################################################"
    say "WARNING: deploy/check-arm64.sh could not run here (exit 77): ${reason:-see its output above}"
    say "WARNING: the edge runtime was NOT tested on arm64; CI goes on without it"
    say "WARNING: ######################################################################"
  elif [ "$rc" != 0 ]; then
    say "deploy/check-arm64.sh FAILED (exit $rc)"
    exit "$rc"
  fi
fi
say "done"
