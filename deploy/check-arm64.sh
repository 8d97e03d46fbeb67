#!/usr/bin/env bash
# deploy/check-arm64.sh - run the edge runtime on a Debian bookworm arm64
# userland (what Raspberry Pi OS 64-bit is: bookworm, arm64, Python 3.11)
# under qemu-user emulation. See deploy/README.md, "Testing on arm64".
#
#   1. host setup: apt-get installs debootstrap, qemu-user-static,
#      binfmt-support when missing; binfmt_misc is mounted and qemu-aarch64
#      enabled
#   2. a bookworm arm64 root (debootstrap --variant=minbase), built once and
#      cached outside the checkout ($ARTOO_ARM64_ROOT)
#   3. in a throw-away overlay of that root: a venv, `pip install <checkout>`
#      (base dependencies only: no torch), artoo-tx -> artoo-rx round trip
#   4. the arm64 waveform against the x86 one from this host's Python
#   5. bad inputs (over-long text, unknown command, missing directory, a FLAC
#      header claiming 2^36 samples) fail with one-line errors
#   6. deploy/install.sh --dry-run detects arm64 natively
#
# Exit status: 0 all passed, 1 a check failed, 2 bad usage, 77 this machine
# cannot run it (not root, no binfmt_misc, packages not installable, no
# Debian mirror): the reason is printed as a loud WARNING.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
REPO=$(pwd)
PROG=deploy/check-arm64.sh

SUITE=bookworm
ARCH=arm64
INCLUDE=python3,python3-venv,python3-pip,libsndfile1,libportaudio2
KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
FALLBACK_MIRROR=http://deb.debian.org/debian
HOST_PACKAGES=(debootstrap qemu-user-static binfmt-support debian-archive-keyring)
# The cache lives outside the checkout: a root is ~400 MB of arm64 binaries
# that must never end up in git, in the checkout copy or in pip's build.
ROOT=${ARTOO_ARM64_ROOT:-/var/cache/artoo/arm64-bookworm}
ROOT=${ROOT%/}
STAMP_NAME=.artoo-root-complete
# What the stamp must say for a cached root to be reused: a change of suite,
# architecture or package list builds a new root instead of testing a stale one.
SPEC="suite=$SUITE arch=$ARCH variant=minbase include=$INCLUDE"
PYTHON=${PYTHON:-python3}
MAX_LSB=${ARTOO_ARM64_MAX_LSB:-2}
MESSAGE="<STOP> go"
# Paths inside the root.
VENV=/opt/artoo-check
SRC=/src/artoo
EXIT_SKIP=77

usage() {
    cat <<EOF
Usage: bash $PROG [--check-only] [--rebuild] [-h|--help]

Tests the Artoo edge runtime on a Debian $SUITE $ARCH userland (Raspberry Pi
OS 64-bit) under qemu-user emulation: pip install of this checkout without
torch, artoo-tx/artoo-rx round trip, the arm64 waveform against this host's
(within $MAX_LSB LSB), bad-input handling and install.sh --dry-run. Needs root.

  --check-only   only say whether this machine can run the check (changes
                 nothing; exit 0 yes, $EXIT_SKIP no)
  --rebuild      build a fresh $ARCH root even if a cached one is complete
  -h, --help     this help

Environment:
  ARTOO_ARM64_ROOT     cached root (default /var/cache/artoo/arm64-bookworm);
                       built in a temp dir beside it and renamed into place
                       only when debootstrap succeeded
  ARTOO_ARM64_MIRROR   Debian mirror for debootstrap (default: the host's apt
                       sources, else $FALLBACK_MIRROR)
  ARTOO_ARM64_MAX_LSB  allowed arm64/x86 waveform difference (default 2)
  PYTHON               host Python for the x86 reference (default python3)

Exit status: 0 passed, 1 a check failed, 2 bad usage, $EXIT_SKIP cannot run here.
The host's pip configuration, CA bundle and local package directories are
made visible inside the root, so pip reaches the same indexes as on the host.
EOF
}

CHECK_ONLY=0
REBUILD=0
while (($#)); do
    case $1 in
    --check-only) CHECK_ONLY=1 ;;
    --rebuild) REBUILD=1 ;;
    -h | --help)
        usage
        exit 0
        ;;
    *)
        printf '%s: unknown option %s (see --help)\n' "$PROG" "$1" >&2
        exit 2
        ;;
    esac
    shift
done

T0=$(date +%s)
SUMMARY=()
FAILED=0
RUN=""
MERGED=""
BUILD=""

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
note() { SUMMARY+=("      $1"); }
elapsed() { echo "$(($(date +%s) - $1))s"; }

# A skip must never look like a pass in a CI log that nobody reads closely:
# several lines, on stderr, with the reason and what would fix it. The
# "WARNING: reason:" line is what scripts/test.sh repeats.
skip() {
    local reason=$1 fix=${2:-}
    {
        echo
        echo "##############################################################################"
        if ((CHECK_ONLY)); then
            echo "WARNING: $PROG cannot run on this machine."
        else
            echo "WARNING: $PROG did NOT run: the edge runtime was NOT tested on arm64."
        fi
        echo "WARNING: reason: $reason"
        [[ -z $fix ]] || echo "WARNING: to fix: $fix"
        echo "WARNING: exit status $EXIT_SKIP (skipped); nothing about arm64 is known."
        echo "##############################################################################"
    } >&2
    exit "$EXIT_SKIP"
}

# Mount points at or below $1, deepest first (so nested mounts go first).
mounts_under() {
    local dir=$1
    awk -v d="$dir" '$5 == d || index($5, d "/") == 1 { print $5 }' /proc/self/mountinfo |
        awk '{ print length($0) " " $0 }' | sort -rn | cut -d' ' -f2-
}

umount_under() {
    local m
    while read -r m; do
        [[ -n $m ]] || continue
        umount "$m" 2>/dev/null || umount -l "$m" 2>/dev/null || echo "warning: cannot unmount $m" >&2
    done < <(mounts_under "$1")
}

# rm -rf that never crosses into a mount (a leftover bind of /dev or of the
# host's package directories must not be emptied) and refuses while anything
# is still mounted below the directory.
safe_rm() {
    local dir=$1
    [[ -n $dir && $dir != / && -e $dir ]] || return 0
    umount_under "$dir"
    if [[ -n "$(mounts_under "$dir")" ]]; then
        echo "warning: still mounted below $dir; left in place" >&2
        return 0
    fi
    rm -rf --one-file-system -- "$dir"
}

# in_group CMD...: run CMD in its own process group and wait for it. bash runs a
# trap only once the foreground command has finished, which for debootstrap
# or pip under emulation is minutes; `wait` is interrupted at once, and the
# trap then stops the whole group before unmounting and removing its files.
CHILD=""
in_group() {
    local rc=0
    setsid "$@" &
    CHILD=$!
    wait "$CHILD" || rc=$?
    CHILD=""
    return "$rc"
}

stop_child() {
    [[ -n $CHILD ]] || return 0
    kill -TERM -- "-$CHILD" 2>/dev/null || kill -TERM "$CHILD" 2>/dev/null || true
    for _ in {1..20}; do
        kill -0 -- "-$CHILD" 2>/dev/null || break
        sleep 0.5
    done
    kill -KILL -- "-$CHILD" 2>/dev/null || true
    wait "$CHILD" 2>/dev/null || true
    CHILD=""
}

cleanup() {
    local rc=$?
    stop_child
    if [[ -n $RUN ]]; then safe_rm "$RUN"; fi
    if [[ -n $BUILD ]]; then
        safe_rm "$BUILD"
        rm -f -- "$BUILD.log"
    fi
    exit "$rc"
}
trap cleanup EXIT
# Make Ctrl-C and SIGTERM go through the EXIT trap, which unmounts.
trap 'exit 130' INT
trap 'exit 143' TERM

# --- host setup ----------------------------------------------------------------

BINFMT_DIR=/proc/sys/fs/binfmt_misc
BINFMT=$BINFMT_DIR/qemu-aarch64

missing_host_packages() {
    local p
    for p in "${HOST_PACKAGES[@]}"; do
        if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed'; then
            echo "$p"
        fi
    done
}

binfmt_enabled() { [[ -r $BINFMT ]] && head -n1 "$BINFMT" | grep -qx enabled; }

# Mounting is what the whole check rests on (binfmt_misc, the overlay, /proc);
# an unprivileged container is root without CAP_SYS_ADMIN, so try it for real.
can_mount() {
    local d rc=0
    d=$(mktemp -d "${TMPDIR:-/tmp}/artoo-mnt.XXXXXX")
    mount -t tmpfs -o size=1m artoo-probe "$d" 2>/dev/null || rc=1
    if ((rc == 0)); then umount "$d"; fi
    rmdir "$d"
    return "$rc"
}

host_setup() {
    section "host setup"
    [[ $(uname -s) == Linux ]] || skip "not Linux ($(uname -s)): needs binfmt_misc and qemu-user"
    ((EUID == 0)) || skip "not root: debootstrap, chroot and mount need root" "sudo bash $PROG"
    can_mount || skip "cannot mount as root here (an unprivileged container without CAP_SYS_ADMIN?)" \
        "run it on a VM or a privileged container"
    ok "root, mount works"

    local missing
    mapfile -t missing < <(missing_host_packages)
    if ((${#missing[@]})); then
        if ((CHECK_ONLY)); then
            command -v apt-get >/dev/null 2>&1 ||
                skip "missing ${missing[*]} and no apt-get" "install them with the system's package manager"
            ok "missing ${missing[*]}: a real run installs them with apt-get"
        else
            echo "installing ${missing[*]} with apt-get"
            if ! { DEBIAN_FRONTEND=noninteractive apt-get update -qq &&
                DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
                    "${missing[@]}" >/dev/null; }; then
                skip "apt-get could not install ${missing[*]}" \
                    "apt-get install ${HOST_PACKAGES[*]} (needs a reachable Debian/Ubuntu mirror)"
            fi
            ok "installed ${missing[*]}"
        fi
    else
        ok "host packages: ${HOST_PACKAGES[*]}"
    fi

    if [[ ! -e $BINFMT_DIR/register ]]; then
        if ((CHECK_ONLY)); then
            grep -qw binfmt_misc /proc/filesystems ||
                skip "the kernel has no binfmt_misc" "a kernel with CONFIG_BINFMT_MISC"
            ok "binfmt_misc not mounted: a real run mounts it"
        else
            mount -t binfmt_misc binfmt_misc "$BINFMT_DIR" 2>/dev/null ||
                skip "binfmt_misc is not mounted and cannot be mounted on $BINFMT_DIR" \
                    "modprobe binfmt_misc; mount -t binfmt_misc binfmt_misc $BINFMT_DIR"
        fi
    fi
    if ((CHECK_ONLY)) && ! binfmt_enabled; then
        ok "qemu-aarch64 not enabled in binfmt_misc: a real run enables it"
        return 0
    fi
    if ! binfmt_enabled; then
        update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
    fi
    binfmt_enabled ||
        skip "qemu-aarch64 is not registered in binfmt_misc (update-binfmts --enable qemu-aarch64 failed)" \
            "apt-get install --reinstall qemu-user-static binfmt-support; update-binfmts --enable qemu-aarch64"
    ok "binfmt: qemu-aarch64 enabled ($(sed -n 's/^flags: //p' "$BINFMT"))"
}

# Without the F (fix-binary) flag the kernel looks the interpreter up inside
# the chroot, so it has to be there at its host path.
place_interpreter() {
    local dest=$1 interp
    sed -n 's/^flags: //p' "$BINFMT" | grep -q F && return 0
    interp=$(sed -n 's/^interpreter //p' "$BINFMT")
    [[ -n $interp && -e $interp ]] || return 0
    mkdir -p "$dest$(dirname "$interp")"
    cp -L "$interp" "$dest$interp"
}

# --- the cached arm64 root -------------------------------------------------------

# debootstrap reads no apt configuration: take the mirror the host's apt uses
# for this suite (it is the one known to be reachable), both source formats.
host_mirror() {
    local f uri
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [[ -r $f ]] || continue
        uri=$(awk -v s="$SUITE" '$1 == "deb" {
                i = 2; if ($i ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                if ($(i + 1) == s && $i ~ /^https?:/) { print $i; exit } }' "$f")
        if [[ -n $uri ]]; then
            echo "${uri%/}"
            return 0
        fi
    done
    for f in /etc/apt/sources.list.d/*.sources; do
        [[ -r $f ]] || continue
        # deb822: paragraphs separated by blank lines; Suites may list several.
        uri=$(awk -v s="$SUITE" 'BEGIN { RS = ""; FS = "\n" } {
                u = ""; ok = 0; deb = 0
                for (i = 1; i <= NF; i++) {
                    if ($i ~ /^URIs:/) { split(substr($i, 6), a, " "); u = a[1] }
                    if ($i ~ /^Types:/ && $i ~ /[ \t]deb([ \t]|$)/) deb = 1
                    if ($i ~ /^Suites:/) { n = split(substr($i, 8), b, " "); for (j = 1; j <= n; j++) if (b[j] == s) ok = 1 }
                }
                if (deb && ok && u ~ /^https?:/) { print u; exit } }' "$f")
        if [[ -n $uri ]]; then
            echo "${uri%/}"
            return 0
        fi
    done
    return 1
}

root_complete() { [[ -f $ROOT/$STAMP_NAME ]] && grep -qxF "$SPEC" "$ROOT/$STAMP_NAME"; }

# Build into a temp dir beside the cache and rename only on success: an
# interrupted or failed debootstrap leaves a half root that must never be
# mistaken for the cache.
build_root() {
    local parent mirrors=() m log t0 proxy=""
    parent=$(dirname "$ROOT")
    mkdir -p "$parent"
    local stale
    for stale in "$ROOT".build.* "$ROOT".old.*; do
        [[ -d $stale ]] || continue
        echo "removing leftover $stale"
        safe_rm "$stale"
    done
    if [[ -n ${ARTOO_ARM64_MIRROR:-} ]]; then
        mirrors=("$ARTOO_ARM64_MIRROR")
    else
        m=$(host_mirror || true)
        [[ -z $m ]] || mirrors+=("$m")
        [[ $m == "$FALLBACK_MIRROR" ]] || mirrors+=("$FALLBACK_MIRROR")
    fi
    # An apt proxy (Acquire::http::Proxy) applies to debootstrap's wget too.
    eval "$(apt-config shell proxy Acquire::http::Proxy 2>/dev/null || true)"
    for m in "${mirrors[@]}"; do
        BUILD=$(mktemp -d "$ROOT.build.XXXXXX")
        chmod 0755 "$BUILD"
        place_interpreter "$BUILD"
        log=$BUILD.log
        t0=$(date +%s)
        echo "debootstrap --arch=$ARCH --variant=minbase --include=$INCLUDE $SUITE $BUILD $m"
        echo "(5-10 minutes; log: $log)"
        if in_group env ${proxy:+http_proxy="$proxy"} debootstrap --arch="$ARCH" --variant=minbase \
            --keyring="$KEYRING" --include="$INCLUDE" "$SUITE" "$BUILD" "$m" >"$log" 2>&1; then
            umount_under "$BUILD"
            printf '%s\n' "$SPEC" "mirror=$m" "built=$(date -u +%FT%TZ)" >"$BUILD/$STAMP_NAME"
            if [[ -e $ROOT ]]; then
                mv -- "$ROOT" "$ROOT.old.$$"
            fi
            mv -- "$BUILD" "$ROOT"
            BUILD=""
            safe_rm "$ROOT.old.$$"
            rm -f -- "$log"
            ok "built $SUITE/$ARCH root $ROOT from $m in $(elapsed "$t0")"
            return 0
        fi
        echo "debootstrap from $m failed:"
        tail -n 15 "$log" | sed 's/^/    /'
        safe_rm "$BUILD"
        BUILD=""
        rm -f -- "$log"
    done
    skip "debootstrap of $SUITE/$ARCH failed from ${mirrors[*]}" \
        "check that the mirror is reachable, or set ARTOO_ARM64_MIRROR"
}

ensure_root() {
    section "$SUITE/$ARCH root"
    mkdir -p "$(dirname "$ROOT")"
    # Concurrent runs share the cache: building is exclusive, using is shared
    # (an overlay over a root that another run renames away would break).
    exec 9>"$ROOT.lock"
    flock -x 9
    if ((REBUILD)) || ! root_complete; then
        if ((REBUILD)); then echo "--rebuild: building a fresh root"; fi
        build_root
    else
        ok "reusing $ROOT ($(sed -n 's/^built=//p' "$ROOT/$STAMP_NAME"))"
    fi
    flock -s 9
}

# --- the per-run root: an overlay, so the cache stays pristine --------------------

# Everything a run changes (venv, copies of the host's pip config, the
# checkout) lands in the overlay's upper dir and goes away with it; each run
# starts from the same root. Where overlayfs is not available (some nested
# containers), a full copy of the root does the same, slower.
prepare_run() {
    section "run root"
    RUN=$(mktemp -d "${TMPDIR:-/tmp}/artoo-arm64.XXXXXX")
    MERGED=$RUN/root
    mkdir -p "$RUN/upper" "$RUN/work" "$MERGED"
    if mount -t overlay overlay -o "lowerdir=$ROOT,upperdir=$RUN/upper,workdir=$RUN/work" "$MERGED" 2>/dev/null; then
        ok "overlay over $ROOT at $MERGED"
    else
        cp -a "$ROOT/." "$MERGED/"
        ok "overlayfs not available: copied $ROOT to $MERGED"
    fi
    place_interpreter "$MERGED"
    mount -t proc proc "$MERGED/proc"
    mount --bind /dev "$MERGED/dev"
    # No /sys, on purpose: with the host's /sys visible, onnxruntime's cpuinfo
    # (an aarch64 build reading this x86 machine's CPU lists and cpuinfo)
    # crashes under qemu with SIGSEGV on import. Without it, it only warns.
    # Name resolution for pip (a minbase root has no resolver config).
    cp -L /etc/resolv.conf "$MERGED/etc/resolv.conf" 2>/dev/null || true
    cp -L /etc/hosts "$MERGED/etc/hosts" 2>/dev/null || true
    copy_pip_config
    copy_checkout
    set_inroot
}

# Make a host file visible at the same path inside the root.
copy_in() {
    local src=$1 dest=${2:-$1}
    mkdir -p "$MERGED$(dirname "$dest")"
    cp -L -- "$src" "$MERGED$dest"
}

# pip inside must reach the indexes pip reaches on the host (a proxy index,
# a private CA): copy the config files and the CA bundle, pass the PIP_* and
# proxy variables through, and make local paths the configuration names
# (find-links directories, file:// indexes, constraint files) visible at the
# same place, directories read-only bind-mounted since they can be large.
PIP_ENV=()
copy_pip_config() {
    local f files=() home_root=/root
    files=(/etc/pip.conf /etc/xdg/pip/pip.conf)
    local xdg
    IFS=: read -r -a xdg <<<"${XDG_CONFIG_DIRS:-}"
    for f in "${xdg[@]}"; do [[ -z $f ]] || files+=("$f/pip/pip.conf"); done
    local copied=()
    for f in "${files[@]}"; do
        if [[ -f $f ]]; then
            copy_in "$f"
            copied+=("$f")
        fi
    done
    # Per-user files: the checks run as root inside, whose home is /root.
    for f in .config/pip/pip.conf .pip/pip.conf; do
        if [[ -f $HOME/$f ]]; then
            copy_in "$HOME/$f" "$home_root/$f"
            copied+=("$HOME/$f")
        fi
    done
    if [[ -n ${PIP_CONFIG_FILE:-} && -f $PIP_CONFIG_FILE ]]; then
        copy_in "$PIP_CONFIG_FILE"
        copied+=("$PIP_CONFIG_FILE")
    fi

    local v name
    while IFS= read -r name; do
        PIP_ENV+=("$name=${!name}")
    done < <(compgen -e | grep -E '^(PIP_[A-Z0-9_]+|https?_proxy|HTTPS?_PROXY|no_proxy|NO_PROXY|all_proxy|ALL_PROXY)$' || true)

    # The CA bundle pip on the host trusts (a TLS-intercepting proxy's CA is in
    # there, not in Debian's ca-certificates of the root).
    local ca=""
    for v in "${PIP_CERT:-}" "${REQUESTS_CA_BUNDLE:-}" "${SSL_CERT_FILE:-}" /etc/ssl/certs/ca-certificates.crt; do
        if [[ -n $v && -f $v ]]; then
            ca=$v
            break
        fi
    done
    if [[ -n $ca ]]; then
        copy_in "$ca"
        [[ $ca == /etc/ssl/certs/ca-certificates.crt ]] || copy_in "$ca" /etc/ssl/certs/ca-certificates.crt
        PIP_ENV+=("SSL_CERT_FILE=$ca" "REQUESTS_CA_BUNDLE=$ca")
        [[ -n ${PIP_CERT:-} ]] || PIP_ENV+=("PIP_CERT=$ca")
    fi

    local text p dirs=() tok
    text=$(cat "${copied[@]}" /dev/null 2>/dev/null; printf '%s\n' "${PIP_ENV[@]}")
    while IFS= read -r tok; do
        p=${tok#file://}
        p=${p%/}
        # A file:// index's pages link to ../files or ../../packages: the
        # whole tree above simple/ is needed.
        if [[ $tok == file://* && ${p##*/} == simple ]]; then p=${p%/simple}; fi
        # Never a top-level directory (/tmp, /opt, /root: the root has its
        # own) nor the kernel's file systems.
        case $p in
        /*/* ) ;;
        *) continue ;;
        esac
        case $p in
        /proc/* | /sys/* | /dev/* | /run/*) continue ;;
        esac
        [[ $p == /* && -e $p ]] || continue
        # A path the root already has (/etc/ssl/certs, /usr) is not shadowed.
        if [[ -d $p ]]; then
            if [[ -e $MERGED$p && -n "$(ls -A "$MERGED$p" 2>/dev/null)" ]]; then continue; fi
            mkdir -p "$MERGED$p"
            mount --bind "$p" "$MERGED$p"
            mount -o remount,bind,ro "$MERGED$p" 2>/dev/null || true
            dirs+=("$p")
        elif [[ ! -e $MERGED$p ]]; then
            copy_in "$p"
            dirs+=("$p")
        fi
    done < <(grep -oE '(file://)?/[^[:space:]"'\'',;]+' <<<"$text" | sort -u)
    ok "pip config: ${copied[*]:-none}; CA ${ca:-none}; local paths: ${dirs[*]:-none}"
}

# The working tree as git sees it (tracked and untracked-but-not-ignored
# files, uncommitted edits included), without .git, build output or venvs.
copy_checkout() {
    mkdir -p "$MERGED$SRC"
    if git -C "$REPO" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
        git -C "$REPO" ls-files -z --cached --others --exclude-standard |
            while IFS= read -r -d '' f; do
                # ls-files still lists tracked files deleted in the work tree.
                if [[ -e $f || -L $f ]]; then printf '%s\0' "$f"; fi
            done |
            tar -C "$REPO" --null -T - -cf - | tar -C "$MERGED$SRC" -xf -
    else
        tar -C "$REPO" --exclude=./.git --exclude=./build --exclude=./dist --exclude=./runs \
            --exclude=./.venv --exclude='*.egg-info' --exclude=__pycache__ -cf - . |
            tar -C "$MERGED$SRC" -xf -
    fi
    ok "checkout copied to $SRC ($(du -sh "$MERGED$SRC" | cut -f1))"
}

# Run a command inside the root with a clean environment: nothing of the
# host's (ARTOO_*, a pyenv PATH, PYTHONPATH) leaks in except the pip settings.
INROOT=()
set_inroot() {
    INROOT=(chroot "$MERGED" /usr/bin/env -i
        PATH="$VENV/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
        HOME=/root LANG=C.UTF-8 TMPDIR=/tmp PYTHONDONTWRITEBYTECODE=1
        PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
        "${PIP_ENV[@]}")
}
inroot() { "${INROOT[@]}" "$@"; }

# --- the checks ----------------------------------------------------------------

# Under qemu-user, with no /sys and the host's x86 /proc/cpuinfo, onnxruntime's
# cpuinfo library cannot identify the CPU, and every import of onnxruntime
# prints these lines. A Pi does not; drop them before judging what the CLI
# itself wrote on stderr.
EMU_NOISE='^(Error in cpuinfo: |onnxruntime (cpuid_info )?warning: )'
NOISE_SEEN=0
denoise() {
    if grep -qE "$EMU_NOISE" "$1"; then NOISE_SEEN=1; fi
    grep -vE "$EMU_NOISE" "$1" || true
}

userland() {
    section "arm64 userland"
    local machine arch py codename
    if ! machine=$(inroot uname -m 2>&1); then
        skip "aarch64 binaries do not run under binfmt here: $machine" \
            "update-binfmts --display qemu-aarch64; apt-get install --reinstall qemu-user-static"
    fi
    arch=$(inroot dpkg --print-architecture)
    py=$(inroot /usr/bin/python3 -V 2>&1)
    # shellcheck disable=SC2016  # expanded by the root's sh, from its os-release
    codename=$(inroot sh -c '. /etc/os-release && echo "$VERSION_CODENAME"')
    echo "uname -m: $machine; dpkg: $arch; $py; os-release: $codename"
    if [[ $machine == aarch64 && $arch == arm64 && $codename == "$SUITE" && $py == "Python 3.11."* ]]; then
        ok "uname -m $machine, dpkg $arch, $SUITE, $py"
    else
        fail "userland: uname -m $machine, dpkg $arch, $codename, $py (want aarch64 arm64 $SUITE 3.11)"
    fi
}

INSTALLED=0
install_runtime() {
    section "pip install (no torch)"
    local log=$RUN/pip.log t0 rc=0 versions
    t0=$(date +%s)
    inroot /usr/bin/python3 -m venv "$VENV" >"$log" 2>&1 || rc=$?
    if ((rc == 0)); then
        # The base dependencies only, as install.sh installs them on the Pi.
        in_group "${INROOT[@]}" "$VENV/bin/python3" -m pip install --prefer-binary "$SRC" >>"$log" 2>&1 || rc=$?
    fi
    INSTALL_TIME=$(elapsed "$t0")
    if ((rc != 0)); then
        grep -v '^WARNING: Location' "$log" | tail -n 25 | sed 's/^/    /'
        fail "pip install $SRC in a venv (rc $rc, $INSTALL_TIME)"
        return 0
    fi
    # A source build here means the Pi has to compile it too (and minbase has
    # no compiler, so it could only be pure Python): worth seeing.
    grep -E 'Building wheel for' "$log" | grep -v 'for artoo ' | sed 's/^/    built from source: /' || true
    ok "pip install $SRC in $VENV ($INSTALL_TIME)"
    INSTALLED=1
    versions=$(inroot python3 -c '
from importlib.metadata import version
print(" ".join(f"{n}=={version(n)}" for n in ("artoo", "numpy", "onnxruntime", "soundfile", "sounddevice")))')
    note "$versions"
    if inroot python3 -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torch") is not None)'; then
        ok "torch is not installed"
    else
        fail "torch is installed in the venv: the edge runtime must not pull it in"
    fi
    local imp
    # No ARTOO_MODELS: the CLI must find the models pip installed
    # (<venv>/share/artoo/models), as it does on the Pi.
    if imp=$(inroot python3 -c '
import numpy, onnxruntime, soundfile, sounddevice, edge_runtime.inference as inf
print(inf.resolve_models_dir())' 2>"$RUN/import.err"); then
        ok "imports numpy onnxruntime soundfile sounddevice edge_runtime; models: $imp"
    else
        denoise "$RUN/import.err" | tail -n 5 | sed 's/^/    /'
        fail "importing the edge runtime"
    fi
}

# A fresh state directory starts the sequence number at a random value
# (edge_runtime/seqstate.py), and the sequence number is in the waveform:
# both transmitters start from the same stored value instead.
SEQ_START=100
seed_state() {
    mkdir -p "$1"
    echo "$SEQ_START" >"$1/seq-0"
}

# valid_texts FILE: the texts of the valid messages in artoo-rx --json output,
# one per line.
valid_texts() {
    "$PYTHON" -c '
import json, sys
for line in open(sys.argv[1]):
    line = line.strip()
    if line.startswith("{"):
        m = json.loads(line)
        if m.get("valid"):
            print(m["text"])' "$1"
}

# rx_expect NAME WAV_INSIDE: artoo-rx in the root decodes exactly $MESSAGE.
rx_expect() {
    local name=$1 wav=$2 out=$RUN/rx-$1.out err=$RUN/rx-$1.err rc=0 got
    inroot artoo-rx --input "$wav" --json >"$out" 2>"$err" || rc=$?
    got=$(valid_texts "$out" 2>&1 || true)
    if ((rc == 0)) && [[ $got == "$MESSAGE" ]]; then
        ok "$name: artoo-rx decodes '$MESSAGE'"
    else
        sed 's/^/    /' "$out" "$err" | tail -n 10
        fail "$name: artoo-rx rc $rc, decoded '${got//$'\n'/' | '}' (want '$MESSAGE')"
    fi
}

roundtrip() {
    section "artoo-tx -> artoo-rx on arm64"
    local err=$RUN/tx.err rc=0 t0
    seed_state "$MERGED/tmp/state-x"
    t0=$(date +%s)
    inroot env ARTOO_STATE_DIR=/tmp/state-x artoo-tx --out /tmp/x.wav "$MESSAGE" 2>"$err" || rc=$?
    if ((rc != 0)) || [[ ! -s $MERGED/tmp/x.wav ]]; then
        sed 's/^/    /' "$err"
        fail "artoo-tx --out /tmp/x.wav '$MESSAGE' -> rc $rc"
        return 0
    fi
    ok "artoo-tx --out /tmp/x.wav '$MESSAGE' ($(elapsed "$t0") emulated)"
    rx_expect arm64 /tmp/x.wav
}

compare_x86() {
    section "arm64 waveform vs x86"
    local x86=$RUN/x86.wav st=$RUN/state-x86 err=$RUN/x86.err rc=0 res
    seed_state "$st"
    # This checkout's code and models, on the host's Python: whatever artoo
    # happens to be installed on the host is not what is being compared.
    (cd "$REPO" && PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}" ARTOO_MODELS="$REPO/models" \
        ARTOO_STATE_DIR="$st" "$PYTHON" -m edge_runtime.cli_tx --out "$x86" "$MESSAGE") 2>"$err" || rc=$?
    if ((rc != 0)); then
        sed 's/^/    /' "$err"
        fail "x86 reference: $PYTHON -m edge_runtime.cli_tx on the host -> rc $rc"
        return 0
    fi
    if [[ ! -s $MERGED/tmp/x.wav ]]; then
        fail "x86 comparison: no arm64 waveform"
        return 0
    fi
    rc=0
    res=$("$PYTHON" - "$x86" "$MERGED/tmp/x.wav" "$MAX_LSB" <<'EOF' 2>&1
import sys
import numpy as np
import onnxruntime
import soundfile as sf

a, ra = sf.read(sys.argv[1], dtype="int16")
b, rb = sf.read(sys.argv[2], dtype="int16")
limit = int(sys.argv[3])
if ra != rb or a.shape != b.shape:
    print(f"shape/rate differ: x86 {a.shape} @ {ra} Hz, arm64 {b.shape} @ {rb} Hz")
    sys.exit(1)
d = np.abs(a.astype(np.int32) - b.astype(np.int32))
print(f"{a.size} samples, max |x86 - arm64| = {int(d.max())} LSB, "
      f"{int(np.count_nonzero(d))} samples differ (x86 onnxruntime {onnxruntime.__version__})")
sys.exit(0 if d.max() <= limit else 1)
EOF
) || rc=$?
    echo "$res"
    if ((rc == 0)); then
        ok "waveform within $MAX_LSB LSB of x86: $res"
    else
        fail "waveform vs x86 (limit $MAX_LSB LSB): $res"
    fi
    # And the two directions across architectures.
    cp -- "$x86" "$MERGED/tmp/x86.wav"
    rx_expect "x86 waveform on arm64" /tmp/x86.wav
}

# bad NAME WANT_RC PATTERN... -- COMMAND...: run COMMAND in the root; it must
# exit WANT_RC ("nonzero": anything but 0) with exactly one line on stderr,
# no traceback, matching every extended regex PATTERN (case-insensitive).
BAD_FAILED=()
bad() {
    local name=$1 want=$2 pats=() out=$RUN/bad-$1.out err=$RUN/bad-$1.err rc=0 why=() p lines t0 took
    shift 2
    while [[ $1 != -- ]]; do
        pats+=("$1")
        shift
    done
    shift
    t0=$(date +%s)
    inroot "$@" >"$out" 2>"$err" </dev/null || rc=$?
    took=$(elapsed "$t0")
    denoise "$err" >"$err.clean"
    err=$err.clean
    lines=$(grep -c '' "$err" || true)
    if [[ $want == nonzero ]]; then
        ((rc != 0)) || why+=("rc 0, want nonzero")
    elif [[ $rc != "$want" ]]; then
        why+=("rc $rc, want $want")
    fi
    ((lines == 1)) || why+=("$lines lines on stderr, want 1")
    if grep -qE 'Traceback|MemoryError' "$err"; then why+=("traceback/MemoryError"); fi
    for p in "${pats[@]}"; do
        grep -qiE -- "$p" "$err" || why+=("stderr lacks /$p/")
    done
    BAD_LAST_RC=$rc
    if ((${#why[@]})); then
        sed 's/^/    stderr: /' "$err" | head -n 10
        fail "bad input $name: ${why[*]} ($took)"
        note "  stderr: $(head -n 1 "$err" | cut -c1-200)"
        BAD_FAILED+=("$name")
        return 1
    fi
    ok "bad input $name -> rc $rc ($took): $(head -n 1 "$err" | cut -c1-160)"
}

bad_inputs() {
    section "bad inputs on arm64"
    local long st=/tmp/state-bad
    mkdir -p "$MERGED$st"
    long=$(printf 'go %.0s' {1..3000})
    # Nothing may be written when a command-line message is refused.
    bad too-long 2 'at most|limit|max' '[0-9]' -- \
        env ARTOO_STATE_DIR=$st artoo-tx --out /tmp/y.wav "$long" || true
    if [[ -e $MERGED/tmp/y.wav ]]; then fail "bad input too-long: /tmp/y.wav was written anyway"; fi

    # On stdin a bad line is reported and skipped; the next line still goes
    # out. The exit status may then be 0 or 2 (the help says "2 bad input").
    local rc=0 err=$RUN/bad-stdin.err got
    printf '%s\n%s\n' "$long" "$MESSAGE" |
        inroot env ARTOO_STATE_DIR=$st artoo-tx --out /tmp/z.wav - >/dev/null 2>"$err" || rc=$?
    denoise "$err" >"$err.clean"
    err=$err.clean
    local why=()
    [[ $rc == 0 || $rc == 2 ]] || why+=("rc $rc, want 0 or 2")
    grep -qiE 'line 1' "$err" || why+=("stderr does not name line 1")
    grep -qiE 'at most|limit|max' "$err" || why+=("stderr does not mention the limit")
    if grep -qE 'Traceback' "$err"; then why+=("traceback"); fi
    got=""
    if [[ -s $MERGED/tmp/z.wav ]]; then
        inroot artoo-rx --input /tmp/z.wav --json >"$RUN/rx-stdin.out" 2>/dev/null || true
        got=$(valid_texts "$RUN/rx-stdin.out" || true)
        [[ $got == "$MESSAGE" ]] || why+=("z.wav decodes to '${got//$'\n'/' | '}', want '$MESSAGE'")
    else
        why+=("the next line was not sent (no /tmp/z.wav)")
    fi
    if ((${#why[@]})); then
        sed 's/^/    stderr: /' "$err" | head -n 10
        fail "bad input stdin-too-long: ${why[*]}"
        note "  stderr: $(head -n 1 "$err" | cut -c1-200)"
        BAD_FAILED+=("stdin-too-long")
    else
        ok "bad input stdin-too-long -> rc $rc, line 2 sent: $(head -n 1 "$err" | cut -c1-120)"
    fi

    # --out keeps it off the (absent) speaker: if the text were accepted, the
    # check must fail on the message, not pass on a missing audio device.
    # The suggestion is checked as some <CMD> other than <FOO> itself.
    if bad unknown-command 2 'unknown command' \
        -- env ARTOO_STATE_DIR=$st artoo-tx --out /tmp/foo.wav "<FOO>" &&
        ! grep -oE '<[A-Z_]+>' "$RUN/bad-unknown-command.err" | grep -qvx '<FOO>'; then
        fail "bad input unknown-command: no nearest command suggested"
        BAD_FAILED+=("unknown-command")
    fi

    # Named as a directory, not only as the prefix of the file name.
    bad missing-dir 2 '/nonexistent/dir([^/]|$)|director(y|ies).*/nonexistent/dir|/nonexistent/dir.*director(y|ies)' -- \
        env ARTOO_STATE_DIR=$st artoo-tx --out /nonexistent/dir/x.wav go || true

    # A small FLAC whose STREAMINFO claims 2^36 - 1 samples (256 GiB as
    # float32): the reader must refuse the header, not allocate it. The
    # address-space limit keeps a regression from taking the host's memory.
    local mk
    if ! mk=$(inroot python3 - /tmp/huge.flac <<'EOF' 2>&1
import sys
import numpy as np
import soundfile as sf

path = sys.argv[1]
t = np.arange(4000) / 16000
x = 0.3 * np.sin(2 * np.pi * 440 * t) + 0.05 * np.random.default_rng(0).standard_normal(t.size)
sf.write(path, x, 16000, format="FLAC", subtype="PCM_16")
b = bytearray(open(path, "rb").read())
assert b[:4] == b"fLaC" and b[4] & 0x7F == 0, "first metadata block is not STREAMINFO"
# STREAMINFO body starts at 8; total samples = low 36 bits of bytes 18..25.
off = 8 + 10
v = int.from_bytes(b[off:off + 8], "big")
mask = (1 << 36) - 1
b[off:off + 8] = ((v & ~mask) | mask).to_bytes(8, "big")
open(path, "wb").write(b)
print(f"{len(b)} bytes, header claims {sf.info(path).frames} samples")
EOF
    ); then
        printf '%s\n' "$mk" | tail -n 5 | sed 's/^/    /'
        fail "bad input huge-flac: could not build the test file"
        BAD_FAILED+=("huge-flac")
        return 0
    fi
    echo "huge.flac: $mk"
    bad huge-flac nonzero -- \
        sh -c 'ulimit -v 8388608 2>/dev/null; exec timeout 120 artoo-rx --input /tmp/huge.flac --json' || true
    if [[ $BAD_LAST_RC == 124 ]]; then
        fail "bad input huge-flac: artoo-rx still ran after 120 s (killed), not quickly refused"
        BAD_FAILED+=("huge-flac")
    fi
}

dry_run() {
    section "install.sh --dry-run on arm64"
    local log=$RUN/install-dry.log rc=0
    # env -i in inroot: ARTOO_ARCH is unset, so the script detects the
    # architecture itself, as on the Pi.
    inroot bash "$SRC/deploy/install.sh" --dry-run >"$log" 2>&1 || rc=$?
    if ((rc == 0)) && grep -q 'architecture: arm64' "$log"; then
        ok "install.sh --dry-run -> rc 0, $(grep -m1 'architecture:' "$log" | sed 's/^==> //')"
    else
        sed 's/^/    /' "$log" | tail -n 20
        fail "install.sh --dry-run -> rc $rc$(grep -q 'architecture: arm64' "$log" || echo ', no "architecture: arm64"')"
    fi
}

# --- main ------------------------------------------------------------------------

host_setup
if ((CHECK_ONLY)); then
    section "summary"
    printf '%s\n' "${SUMMARY[@]}"
    echo "$PROG: this machine can run the arm64 check (root: $ROOT$(root_complete && echo ', cached' || echo ', to be built'))"
    exit 0
fi

T_ROOT=$(date +%s)
ensure_root
ROOT_TIME=$(elapsed "$T_ROOT")
prepare_run
userland
INSTALL_TIME=-
T_CHECKS=$(date +%s)
install_runtime
T_RUN=$(date +%s)
if ((INSTALLED)); then
    roundtrip
    compare_x86
    bad_inputs
fi
RUN_TIME=$(elapsed "$T_RUN")
dry_run
CHECKS_TIME=$(elapsed "$T_CHECKS")

if ((NOISE_SEEN)); then
    note "(onnxruntime's cpuinfo warnings under emulation were left out of the stderr checks)"
fi

section "summary"
printf '%s\n' "${SUMMARY[@]}"
echo "timings: root $ROOT_TIME, pip install $INSTALL_TIME, runtime checks $RUN_TIME (emulated), all checks $CHECKS_TIME, total $(elapsed "$T0")"
if ((${#BAD_FAILED[@]})); then
    echo "bad-input checks failing: ${BAD_FAILED[*]}"
fi
if ((FAILED)); then
    echo "$PROG: FAILED"
    exit 1
fi
echo "$PROG: all checks passed"
