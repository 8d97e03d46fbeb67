#!/usr/bin/env bash
# deploy/check.sh - CI check for deploy/ (run from anywhere; uses the repo root).
#
#   1. shellcheck deploy/*.sh (installs shellcheck with apt-get when missing)
#   2. deploy/install.sh --dry-run (install, --with-tx, --uninstall) exits 0,
#      and a 32-bit ARM system is refused
#   3. systemd-analyze verify on the rendered units, and their sandbox:
#      `systemd-analyze security --offline=true` must score each service
#      <= SECURITY_MAX (when systemd-analyze exists; --offline needs >= 250)
#   4. the edge dependencies resolve as aarch64 (or pure-Python) wheels for
#      CPython 3.11 (Bookworm) and 3.13 (Trixie): needs network to PyPI
#
# Environment: PYTHON (default python3) runs pip; ARTOO_CHECK_PYTHONS
# (default "3.11 3.13") the target versions; ARTOO_CHECK_OFFLINE=1 skips step 4.
set -euo pipefail

# The highest acceptable `systemd-analyze security` exposure score (0.0 best,
# 10.0 worst) for artoo-rx.service and artoo-tx@.service.
SECURITY_MAX=3.0

cd "$(dirname "${BASH_SOURCE[0]}")/.."
PYTHON=${PYTHON:-python3}
read -r -a TARGETS <<<"${ARTOO_CHECK_PYTHONS:-3.11 3.13}"
PLATFORMS=(manylinux2014_aarch64 manylinux_2_17_aarch64 manylinux_2_28_aarch64)
FALLBACK_DEPS=(numpy onnxruntime soundfile sounddevice)

WORK=$(mktemp -d "${TMPDIR:-/tmp}/artoo-check.XXXXXX")
trap 'rm -rf -- "$WORK"' EXIT
SUMMARY=()
FAILED=0

section() { printf '\n=== %s\n' "$*"; }
ok() {
    printf 'ok: %s\n' "$1"
    SUMMARY+=("ok    $1")
}
fail() {
    printf 'FAIL: %s\n' "$1" >&2
    SUMMARY+=("FAIL  $1")
    FAILED=1
}

# --- 1. shellcheck -----------------------------------------------------------
section "shellcheck"
if ! command -v shellcheck >/dev/null 2>&1; then
    SUDO=()
    if ((EUID != 0)) && command -v sudo >/dev/null 2>&1; then SUDO=(sudo); fi
    echo "shellcheck not found; installing it with apt-get"
    if ! { "${SUDO[@]}" apt-get update -qq && "${SUDO[@]}" apt-get install -y -qq shellcheck >/dev/null; }; then
        echo "apt-get could not install shellcheck"
    fi
fi
if command -v shellcheck >/dev/null 2>&1; then
    if shellcheck -x deploy/*.sh; then
        ok "shellcheck $(shellcheck --version | sed -n 's/^version: //p'): $(echo deploy/*.sh)"
    else
        fail "shellcheck deploy/*.sh"
    fi
else
    fail "shellcheck could not be installed"
fi

# --- 2. install.sh --dry-run -------------------------------------------------
section "install.sh --dry-run"
dry() { # dry NAME EXPECTED_RC PATTERN... -- ARGS...
    local name=$1 want=$2 log=$WORK/dry-$1.log rc=0 pat missing=()
    shift 2
    local pats=()
    while [[ $1 != -- ]]; do
        pats+=("$1")
        shift
    done
    shift
    bash deploy/install.sh "$@" >"$log" 2>&1 || rc=$?
    for pat in "${pats[@]}"; do
        grep -qF -- "$pat" "$log" || missing+=("$pat")
    done
    if [[ $rc != "$want" ]] || ((${#missing[@]})); then
        sed 's/^/    /' "$log"
        fail "${ARTOO_ARCH:+ARTOO_ARCH=$ARTOO_ARCH }install.sh $* -> rc $rc (want $want)${missing[*]:+, missing: ${missing[*]}}"
    else
        ok "${ARTOO_ARCH:+ARTOO_ARCH=$ARTOO_ARCH }install.sh $* -> rc $rc"
    fi
}
dry install 0 "[dry-run]" "artoo-rx.service" "python3 -m venv /opt/artoo" "pip install" -- --dry-run
dry with-tx 0 "artoo-tx.socket" "ListenStream=/run/artoo/tx.sock" "Accept=yes" -- --dry-run --with-tx
dry prefix 0 "/tmp/artoo-check-prefix/bin/artoo-service rx" -- --dry-run --prefix /tmp/artoo-check-prefix
dry uninstall 0 "keeping /etc/artoo" "artoo-rx.service" -- --dry-run --uninstall
# An installed-looking prefix: --uninstall would remove it, --dry-run must not.
mkdir -p "$WORK/installed/bin"
touch "$WORK/installed/.artoo-install"
dry uninstall-prefix 0 "[dry-run] rm -rf -- $WORK/installed" -- --dry-run --uninstall --purge --prefix "$WORK/installed"
[[ -e $WORK/installed/.artoo-install ]] || fail "--dry-run --uninstall removed $WORK/installed"
ARTOO_ARCH=armhf dry armhf 1 "64-bit" -- --dry-run
[[ ! -e /tmp/artoo-check-prefix ]] || fail "--dry-run created /tmp/artoo-check-prefix"
cat "$WORK/dry-install.log"

# --- 3. systemd-analyze verify -----------------------------------------------
section "systemd units"
if command -v systemd-analyze >/dev/null 2>&1; then
    # A stand-in prefix, so that verify finds the ExecStart= binaries.
    fake=$WORK/prefix
    mkdir -p "$fake/bin" "$WORK/units"
    ln -s "$(command -v python3)" "$fake/bin/python3"
    cp deploy/artoo-service.py "$fake/bin/artoo-service"
    bash deploy/install.sh --prefix "$fake" --render-units "$WORK/units" >/dev/null
    # The template is checked through an instance, as systemd runs it.
    cp "$WORK/units/artoo-tx@.service" "$WORK/units/artoo-tx@0.service"
    verify_log=$WORK/verify.log
    # verify exits 0 even for unknown keys and bad values: any output fails.
    rc=0
    (cd "$WORK/units" && systemd-analyze verify --man=no \
        ./artoo-rx.service ./artoo-tx.socket ./artoo-tx@0.service) >"$verify_log" 2>&1 || rc=$?
    if ((rc == 0)) && [[ ! -s $verify_log ]]; then
        ok "systemd-analyze verify: artoo-rx.service artoo-tx.socket artoo-tx@.service"
    else
        sed 's/^/    /' "$verify_log"
        fail "systemd-analyze verify (rc $rc)"
    fi

    # The sandbox: the overall exposure of each service, from the line
    # "-> Overall exposure level for artoo-rx.service: 1.1 OK :-)".
    sd_version=$(systemd-analyze --version | sed -n '1s/^systemd \([0-9]*\).*/\1/p')
    if ((${sd_version:-0} < 250)); then
        echo "systemd-analyze ${sd_version:-?} has no security --offline (needs 250); sandbox score skipped"
        SUMMARY+=("skip  systemd-analyze security (systemd ${sd_version:-?} < 250)")
    else
        for u in artoo-rx.service artoo-tx@0.service; do
            sec_log=$WORK/security-$u.log
            rc=0
            systemd-analyze security --offline=true --no-pager "$WORK/units/$u" >"$sec_log" 2>&1 || rc=$?
            score=$(sed -n 's/.*Overall exposure level for [^:]*: \([0-9][0-9.]*\) .*/\1/p' "$sec_log" | tail -n 1)
            if ((rc != 0)) || [[ -z $score ]]; then
                sed 's/^/    /' "$sec_log"
                fail "systemd-analyze security $u: no score (rc $rc)"
            elif awk -v s="$score" -v max="$SECURITY_MAX" 'BEGIN { exit !(s > max) }'; then
                grep -F '✗' "$sec_log" | sed 's/^/    /' || true
                fail "systemd-analyze security ${u/@0/@}: $score > $SECURITY_MAX"
            else
                ok "systemd-analyze security ${u/@0/@}: $score (<= $SECURITY_MAX)"
            fi
        done
    fi
else
    echo "systemd-analyze not found; skipped"
    SUMMARY+=("skip  systemd-analyze verify (not installed)")
    SUMMARY+=("skip  systemd-analyze security (not installed)")
fi

# --- 4. aarch64 wheels -------------------------------------------------------
section "aarch64 wheels"
# The edge dependencies as pyproject.toml declares them (the same specifiers
# pip sees on the Pi); the four names if pyproject cannot be read.
mapfile -t DEPS < <("$PYTHON" - <<'EOF' 2>/dev/null || true
import tomllib
with open("pyproject.toml", "rb") as fh:
    print("\n".join(tomllib.load(fh)["project"]["dependencies"]))
EOF
)
((${#DEPS[@]})) || DEPS=("${FALLBACK_DEPS[@]}")
echo "requirements: ${DEPS[*]}"

if [[ ${ARTOO_CHECK_OFFLINE:-0} == 1 ]]; then
    echo "ARTOO_CHECK_OFFLINE=1: skipped"
    SUMMARY+=("skip  aarch64 wheels (offline)")
else
    platform_args=()
    for p in "${PLATFORMS[@]}"; do platform_args+=(--platform "$p"); done
    for py in "${TARGETS[@]}"; do
        dest=$WORK/wheels-$py
        log=$WORK/pip-$py.log
        echo "--- CPython $py, ${PLATFORMS[*]}"
        if ! "$PYTHON" -m pip download --disable-pip-version-check --only-binary=:all: \
            "${platform_args[@]}" --python-version "$py" --implementation cp \
            -d "$dest" "${DEPS[@]}" >"$log" 2>&1; then
            grep -v '^WARNING: Location' "$log" | tail -20 | sed 's/^/    /'
            fail "cp${py/./} aarch64: pip download failed"
            continue
        fi
        bad=()
        wheels=()
        for f in "$dest"/*; do
            name=${f##*/}
            wheels+=("$name")
            # Binary wheels must be for aarch64; pure-Python ones say "any".
            if [[ $name != *.whl ]] || [[ $name != *aarch64* && $name != *-any.whl ]]; then
                bad+=("$name")
            fi
        done
        printf '    %s\n' "${wheels[@]}"
        if ((${#bad[@]})); then
            fail "cp${py/./} aarch64: not aarch64 wheels: ${bad[*]}"
        else
            ok "cp${py/./} aarch64: ${#wheels[@]} wheels"
            for w in "${wheels[@]}"; do SUMMARY+=("        $w"); done
        fi
    done
fi

# --- summary -----------------------------------------------------------------
section "summary"
printf '%s\n' "${SUMMARY[@]}"
if ((FAILED)); then
    echo "deploy/check.sh: FAILED"
    exit 1
fi
echo "deploy/check.sh: all checks passed"
