#!/usr/bin/env bash
# deploy/install.sh - install the Artoo edge runtime as systemd services on
# Raspberry Pi OS Bookworm 64-bit (Debian 12). See deploy/README.md.
#
#   sudo bash deploy/install.sh              # receiver (artoo-rx.service)
#   sudo bash deploy/install.sh --with-tx    # + transmit socket /run/artoo/tx.sock
#   bash deploy/install.sh --dry-run         # show what would happen (no root needed)
#   sudo bash deploy/install.sh --uninstall [--purge]
#
# Safe to re-run: every step checks first (apt packages, user, venv, config).
set -euo pipefail

umask 022 # the venv and config must be readable by the service user

SCRIPT_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$SCRIPT_DIR/.." && pwd)

PREFIX=/opt/artoo
ETC_DIR=/etc/artoo
CONFIG=$ETC_DIR/artoo.toml
UNIT_DIR=/etc/systemd/system
STATE_DIR=/var/lib/artoo
SVC_USER=artoo
MARKER=.artoo-install
# The venv is built on Debian's own interpreter, never a python3 that happens
# to be first on root's PATH (pyenv, conda): the service user must be able to
# run it. ARTOO_PYTHON overrides.
SYS_PYTHON=${ARTOO_PYTHON:-/usr/bin/python3}
# libsndfile1: a fallback for soundfile builds without the bundled library;
# alsa-utils: arecord/aplay/alsamixer for picking and testing devices.
APT_PACKAGES=(libportaudio2 libsndfile1 python3-venv python3-pip alsa-utils)
RX_UNITS=(artoo-rx.service)
TX_UNITS=(artoo-tx.socket artoo-tx@.service)

DRY_RUN=0
UNINSTALL=0
PURGE=0
WITH_TX=0
NO_RX=0
RENDER_DIR=""

usage() {
    cat <<EOF
Usage: bash deploy/install.sh [OPTIONS]

Installs the Artoo edge runtime (numpy + onnxruntime, no torch) from this
checkout ($REPO) into a venv, the shipped models, /etc/artoo/artoo.toml
(only if absent) and the systemd units.

Options:
  --prefix DIR     venv location (default: $PREFIX)
  --with-tx        also install and enable the transmit socket
                   (artoo-tx.socket + artoo-tx@.service, /run/artoo/tx.sock)
  --no-rx          install artoo-rx.service but do not enable it
                   (a transmit-only robot such as the Pi Zero 2W)
  --dry-run        print every action prefixed with [dry-run]; change nothing
                   (works as a normal user and on any Debian machine)
  --uninstall      stop and remove the units, the venv and /var/lib/artoo;
                   keeps $ETC_DIR
  --purge          with --uninstall: also remove $ETC_DIR and the user $SVC_USER
  --render-units DIR
                   write the rendered unit files to DIR and exit
                   (for image builds and CI checks)
  -h, --help       this help

Requires Raspberry Pi OS / Debian 12 64-bit (arm64); 32-bit ARM is refused
because onnxruntime publishes no 32-bit ARM wheels.
EOF
}

say() { printf '==> %s\n' "$*"; }
warn() { printf 'warning: %s\n' "$*" >&2; }
die() {
    printf 'error: %s\n' "$*" >&2
    exit 1
}

quote() {
    local out="" a
    for a in "$@"; do
        if [[ $a =~ ^[A-Za-z0-9_./:=@%+,-]+$ ]]; then
            out+="$a "
        else
            out+="${a@Q} "
        fi
    done
    printf '%s' "${out% }"
}

# Run a command, or only print it under --dry-run.
run() {
    if ((DRY_RUN)); then
        printf '[dry-run] %s\n' "$(quote "$@")"
    else
        printf '+ %s\n' "$(quote "$@")"
        "$@"
    fi
}

# write_file DEST MODE < content: atomic write, skipped when unchanged.
write_file() {
    local dest=$1 mode=$2 content tmp
    content=$(cat)
    if ((DRY_RUN)); then
        printf '[dry-run] write %s (mode %s):\n' "$dest" "$mode"
        printf '%s\n' "$content" | sed 's/^/[dry-run]   | /'
        return 0
    fi
    if [[ -f $dest ]] && cmp -s "$dest" <(printf '%s\n' "$content"); then
        say "$dest is up to date"
        return 0
    fi
    printf '+ write %s\n' "$dest"
    tmp=$(mktemp "$dest.XXXXXX")
    printf '%s\n' "$content" >"$tmp"
    chmod "$mode" "$tmp"
    mv -f "$tmp" "$dest"
}

sed_escape() { printf '%s' "$1" | sed -e 's/[\\|&]/\\&/g'; }

# render TEMPLATE: the unit template with @PREFIX@, @CONFIG@, @USER@ filled in.
render() {
    sed -e "s|@PREFIX@|$(sed_escape "$PREFIX")|g" \
        -e "s|@CONFIG@|$(sed_escape "$CONFIG")|g" \
        -e "s|@USER@|$(sed_escape "$SVC_USER")|g" "$1"
}

have_systemd() { [[ -d /run/systemd/system ]]; }

parse_args() {
    while (($#)); do
        case $1 in
        --prefix)
            (($# >= 2)) || die "--prefix needs a directory"
            PREFIX=$2
            shift
            ;;
        --prefix=*) PREFIX=${1#--prefix=} ;;
        --with-tx) WITH_TX=1 ;;
        --no-rx) NO_RX=1 ;;
        --dry-run) DRY_RUN=1 ;;
        --uninstall) UNINSTALL=1 ;;
        --purge) PURGE=1 ;;
        --render-units)
            (($# >= 2)) || die "--render-units needs a directory"
            RENDER_DIR=$2
            shift
            ;;
        -h | --help)
            usage
            exit 0
            ;;
        *)
            printf 'error: unknown option %s (see --help)\n' "$1" >&2
            exit 2
            ;;
        esac
        shift
    done
    if ((PURGE && !UNINSTALL)); then
        die "--purge only goes with --uninstall"
    fi
    [[ $PREFIX == /* ]] || die "--prefix must be an absolute path (got '$PREFIX')"
    [[ $PREFIX != *[[:space:]]* ]] || die "--prefix must not contain spaces (systemd ExecStart=)"
    PREFIX=${PREFIX%/}
    [[ -n $PREFIX ]] || die "--prefix / is not allowed"
}

# Refuse 32-bit ARM. ARTOO_ARCH (a dpkg architecture) overrides the detection,
# for tests.
check_arch() {
    local arch machine model=""
    if [[ -n ${ARTOO_ARCH:-} ]]; then
        arch=$ARTOO_ARCH
        machine=$ARTOO_ARCH
    else
        arch=$(dpkg --print-architecture 2>/dev/null || echo unknown)
        machine=$(uname -m)
    fi
    if [[ -r /proc/device-tree/model ]]; then
        model=$(tr -d '\0' </proc/device-tree/model)
    fi
    case "$arch/$machine" in
    armhf/* | armel/* | arm/* | */armv6l | */armv7l | */armv8l | */arm)
        cat >&2 <<EOF
error: this is a 32-bit ARM system (dpkg architecture: $arch, kernel: $machine${model:+, $model}).
  Artoo needs a 64-bit OS: onnxruntime publishes no wheels for 32-bit ARM.
  Flash "Raspberry Pi OS Lite (64-bit)" (Bookworm) with Raspberry Pi Imager;
  the Pi Zero 2W and the Pi 5 both run it. A 64-bit kernel under a 32-bit
  (armhf) userland is not enough: 'dpkg --print-architecture' must say arm64.
EOF
        exit 1
        ;;
    arm64/* | */aarch64)
        say "architecture: arm64${model:+ ($model)}"
        ;;
    amd64/* | */x86_64)
        say "architecture: $arch - not a Raspberry Pi; fine for testing"
        ;;
    *)
        warn "untested architecture $arch/$machine: onnxruntime may have no wheels for it"
        ;;
    esac
}

check_root() {
    if ((EUID != 0)); then
        if ((DRY_RUN)); then
            say "not root: fine for --dry-run (a real run needs sudo)"
        else
            die "run as root: sudo bash $0 $(quote "${ORIG_ARGS[@]}")"
        fi
    fi
}

check_python() {
    if [[ ! -x $SYS_PYTHON ]]; then
        ((DRY_RUN)) || die "$SYS_PYTHON not found (apt-get install python3-venv)"
        warn "$SYS_PYTHON not found (apt installs python3-venv)"
        return 0
    fi
    if ! "$SYS_PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
        local msg
        msg="$SYS_PYTHON is $("$SYS_PYTHON" -V 2>&1); Artoo needs >= 3.11 (Debian 12 ships 3.11)"
        ((DRY_RUN)) || die "$msg"
        warn "$msg"
        return 0
    fi
    say "python: $SYS_PYTHON ($("$SYS_PYTHON" -V 2>&1))"
}

install_apt_packages() {
    local missing=() p
    # socat: the documented client for /run/artoo/tx.sock.
    if ((WITH_TX)); then APT_PACKAGES+=(socat); fi
    for p in "${APT_PACKAGES[@]}"; do
        if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed'; then
            missing+=("$p")
        fi
    done
    if ((${#missing[@]} == 0)); then
        say "apt packages present: ${APT_PACKAGES[*]}"
        return 0
    fi
    say "apt packages to install: ${missing[*]}"
    run apt-get update -q
    run env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}"
}

create_user() {
    if ! getent group audio >/dev/null 2>&1; then
        run groupadd --system audio
    fi
    if id -u "$SVC_USER" >/dev/null 2>&1; then
        if id -nG "$SVC_USER" | tr ' ' '\n' | grep -qx audio; then
            say "user $SVC_USER exists and is in group audio"
        else
            run usermod -a -G audio "$SVC_USER"
        fi
    else
        run useradd --system --user-group --groups audio \
            --home-dir "$STATE_DIR" --no-create-home \
            --shell /usr/sbin/nologin --comment "Artoo acoustic link" "$SVC_USER"
    fi
}

create_venv() {
    if [[ -x $PREFIX/bin/python3 && -f $PREFIX/pyvenv.cfg ]]; then
        say "venv $PREFIX exists; reusing it"
        return 0
    fi
    if [[ -e $PREFIX && ! -f $PREFIX/$MARKER ]] && [[ -n "$(ls -A "$PREFIX" 2>/dev/null)" ]]; then
        die "$PREFIX exists, is not empty and is not an Artoo venv; choose another --prefix"
    fi
    say "creating venv $PREFIX"
    run "$SYS_PYTHON" -m venv "$PREFIX"
}

install_package() {
    # Build from a clean copy of the checkout, so that running as root leaves
    # no root-owned build/ or *.egg-info behind in the user's clone.
    local stage=/tmp/artoo-src.XXXXXX
    say "installing the edge runtime from $REPO (base dependencies only: no [train] extra, no torch)"
    if ((DRY_RUN)); then
        printf '[dry-run] copy %s -> %s (tar, without .git models build dist runs .venv *.egg-info)\n' "$REPO" "$stage"
    else
        stage=$(mktemp -d "$stage")
        # shellcheck disable=SC2064  # expand now: $stage is local
        trap "rm -rf -- '$stage'" EXIT
        printf '+ copy %s -> %s\n' "$REPO" "$stage"
        tar -C "$REPO" --exclude=./.git --exclude=./models --exclude=./build \
            --exclude=./dist --exclude=./runs --exclude=./.venv --exclude=./.whl \
            --exclude='*.egg-info' --exclude=__pycache__ -cf - . | tar -C "$stage" -xf -
    fi
    run "$PREFIX/bin/python3" -m pip install --disable-pip-version-check \
        --prefer-binary --upgrade-strategy only-if-needed "$stage"
    run "$PREFIX/bin/python3" -c 'import numpy, onnxruntime, soundfile, sounddevice, edge_runtime; print("edge runtime imports: ok")'
    if ((!DRY_RUN)); then
        if "$PREFIX/bin/python3" -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torch") is None)'; then
            warn "torch is installed in $PREFIX; the edge runtime does not need it"
        fi
    fi
}

install_models() {
    local src=$REPO/models
    if [[ -d $src ]] && [[ -n "$(ls -A "$src" 2>/dev/null)" ]]; then
        say "copying models $src -> $PREFIX/models"
        run rm -rf -- "$PREFIX/models"
        run cp -r -- "$src" "$PREFIX/models"
        run chmod -R a+rX "$PREFIX/models"
    else
        warn "no models in $src: put artoo.json and the .onnx files into $PREFIX/models before starting"
        run install -d -m 0755 "$PREFIX/models"
    fi
}

install_wrapper() {
    run install -m 0755 "$SCRIPT_DIR/artoo-service.py" "$PREFIX/bin/artoo-service"
    local rev
    rev=$(git -C "$REPO" rev-parse --short HEAD 2>/dev/null || echo unknown)
    write_file "$PREFIX/$MARKER" 0644 <<EOF
# Written by deploy/install.sh; --uninstall removes only a prefix with this file.
repo=$REPO
commit=$rev
prefix=$PREFIX
EOF
}

install_config() {
    run install -d -m 0755 "$ETC_DIR"
    if [[ -e $CONFIG ]]; then
        say "keeping $CONFIG (never overwritten; the default is $SCRIPT_DIR/artoo.toml)"
    else
        run install -m 0644 "$SCRIPT_DIR/artoo.toml" "$CONFIG"
    fi
}

install_units() {
    local u
    for u in "${RX_UNITS[@]}"; do
        render "$SCRIPT_DIR/systemd/$u" | write_file "$UNIT_DIR/$u" 0644
    done
    if ((WITH_TX)); then
        for u in "${TX_UNITS[@]}"; do
            render "$SCRIPT_DIR/systemd/$u" | write_file "$UNIT_DIR/$u" 0644
        done
    elif [[ -e $UNIT_DIR/artoo-tx.socket ]]; then
        say "artoo-tx.socket is installed from an earlier --with-tx; left as it is"
    fi

    if ! have_systemd; then
        say "systemd is not running here (chroot/container): enabling only; the units start at boot"
    fi
    if have_systemd; then run systemctl daemon-reload; fi
    if ((NO_RX)); then
        say "--no-rx: artoo-rx.service installed, not enabled"
        if have_systemd && systemctl is-enabled --quiet artoo-rx.service 2>/dev/null; then
            run systemctl disable --now artoo-rx.service
        fi
    else
        run systemctl enable artoo-rx.service
        if have_systemd; then run systemctl restart artoo-rx.service; fi
    fi
    if ((WITH_TX)); then
        run systemctl enable artoo-tx.socket
        if have_systemd; then run systemctl restart artoo-tx.socket; fi
    fi
}

do_install() {
    check_arch
    check_root
    install_apt_packages
    check_python
    create_user
    create_venv
    install_package
    install_models
    install_wrapper
    install_config
    install_units
    say "done. Receiver log: journalctl -u artoo-rx -f"
    if ((WITH_TX)); then
        say "send: echo '<STOP> go' | socat - UNIX-CONNECT:/run/artoo/tx.sock"
    fi
    if ((DRY_RUN)); then say "dry run: nothing was changed"; fi
}

do_uninstall() {
    check_root
    local u
    for u in artoo-tx.socket artoo-rx.service; do
        if [[ -e $UNIT_DIR/$u ]]; then
            if have_systemd; then
                run systemctl disable --now "$u"
            else
                run systemctl disable "$u"
            fi
        else
            say "$u: not installed"
        fi
    done
    if have_systemd; then
        run systemctl stop 'artoo-tx@*.service' || true
    fi
    for u in "${RX_UNITS[@]}" "${TX_UNITS[@]}"; do
        if [[ -e $UNIT_DIR/$u ]]; then run rm -f -- "$UNIT_DIR/$u"; fi
    done
    if have_systemd; then
        run systemctl daemon-reload
        run systemctl reset-failed 'artoo-*' || true
    fi
    if [[ -f $PREFIX/$MARKER || -f $PREFIX/pyvenv.cfg ]]; then
        say "removing venv $PREFIX"
        run rm -rf -- "$PREFIX"
    elif [[ -e $PREFIX ]]; then
        warn "$PREFIX is not an Artoo venv (no $MARKER, no pyvenv.cfg); left alone"
    else
        say "venv $PREFIX: not present"
    fi
    if [[ -d $STATE_DIR ]]; then run rm -rf -- "$STATE_DIR"; fi
    if ((PURGE)); then
        for u in artoo-rx.service.d artoo-tx.socket.d artoo-tx@.service.d; do
            if [[ -d $UNIT_DIR/$u ]]; then run rm -rf -- "${UNIT_DIR:?}/$u"; fi
        done
        if [[ -e $ETC_DIR ]]; then run rm -rf -- "$ETC_DIR"; else say "$ETC_DIR: not present"; fi
        if id -u "$SVC_USER" >/dev/null 2>&1; then run userdel "$SVC_USER"; fi
        if getent group "$SVC_USER" >/dev/null 2>&1; then run groupdel "$SVC_USER"; fi
    else
        say "keeping $ETC_DIR (add --purge to remove it and the user $SVC_USER)"
    fi
    say "uninstalled (apt packages left in place)"
    if ((DRY_RUN)); then say "dry run: nothing was changed"; fi
}

do_render() {
    local u
    mkdir -p -- "$RENDER_DIR"
    for u in "${RX_UNITS[@]}" "${TX_UNITS[@]}"; do
        render "$SCRIPT_DIR/systemd/$u" >"$RENDER_DIR/$u"
    done
    say "rendered ${RX_UNITS[*]} ${TX_UNITS[*]} into $RENDER_DIR (prefix $PREFIX)"
}

ORIG_ARGS=("$@")
parse_args "$@"
if [[ -n $RENDER_DIR ]]; then
    do_render
elif ((UNINSTALL)); then
    do_uninstall
else
    do_install
fi
