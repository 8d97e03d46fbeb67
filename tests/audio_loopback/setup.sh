#!/usr/bin/env bash
# Artoo headless audio loopback (Debian/Ubuntu, run as root; no sound card needed).
#
# Starts a private PulseAudio daemon with one null sink "loop" (rate $AUDIO_RATE,
# default 16000) that is the default sink, and whose monitor "loop.monitor" is the
# default source. ALSA's "default" PCM (what PortAudio/sounddevice opens) is routed
# to that daemon, and two named ALSA PCMs make substring selection easy:
#     loop_sink     play into the null sink        (find_device("sink", "output"))
#     loop_monitor  record what the sink plays      (find_device("monitor", "input"))
# Anything played on loop_sink by one process can be recorded on loop_monitor by
# another one. Idempotent: running it again while the loopback is up is a no-op.
# Undo with tests/audio_loopback/teardown.sh.
#
# Environment: AUDIO_RATE (default 16000), ARTOO_LOOPBACK_DIR (run dir, default
# /tmp/artoo-audio-loopback).
set -euo pipefail

RATE=${AUDIO_RATE:-16000}
RUN_DIR=${ARTOO_LOOPBACK_DIR:-/tmp/artoo-audio-loopback}
RUNTIME=$RUN_DIR/pulse
SOCKET=$RUNTIME/native
PIDFILE=$RUN_DIR/pulseaudio.pid
LOG=$RUN_DIR/pulseaudio.log
MARK="# written by artoo tests/audio_loopback/setup.sh; removed by teardown.sh"
PA_CONF=/etc/pulse/client.conf.d/90-artoo-loopback.conf
ALSA_CONF=/etc/alsa/conf.d/90-artoo-loopback.conf
PKGS=(pulseaudio pulseaudio-utils libportaudio2 libasound2-plugins alsa-utils)

say() { echo "artoo loopback: $*"; }
die() { echo "artoo loopback: ERROR: $*" >&2; exit 1; }

[ "$(id -u)" -eq 0 ] || die "run as root (it installs packages and writes /etc/pulse, /etc/alsa)"
[[ "$RATE" =~ ^[0-9]+$ ]] || die "AUDIO_RATE must be an integer sample rate, got '$RATE'"
command -v dpkg-query >/dev/null || die "this script supports Debian/Ubuntu (dpkg/apt) only"

# --- 1. packages, only the missing ones ------------------------------------------------
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null || die "apt-get update failed"
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
    || die "apt-get install ${missing[*]} failed"
fi
command -v pulseaudio >/dev/null || die "pulseaudio not found after installing it"

pa() { PULSE_SERVER=unix:$SOCKET timeout 5 pactl "$@"; }
answers() { pa info >/dev/null 2>&1; }
has_loop() { pa list short sinks 2>/dev/null | awk '{print $2}' | grep -qx loop; }
is_pulse() { [ -n "${1:-}" ] && [ "$(cat /proc/"$1"/comm 2>/dev/null)" = pulseaudio ]; }

# Writes a config file, but never clobbers one that this script did not write.
put_conf() {
  local path=$1 body=$2
  if [ -e "$path" ] && ! grep -qF "$MARK" "$path"; then
    die "$path exists and was not written by this script; not touching it"
  fi
  mkdir -p "$(dirname "$path")"
  printf '%s\n%s\n' "$MARK" "$body" > "$path.tmp.$$"
  mv -f "$path.tmp.$$" "$path"
}

# --- 2. client configuration -----------------------------------------------------------
# Every PulseAudio client (pactl, ALSA's pulse plugin inside PortAudio) finds our socket
# without environment variables, and never autospawns a second daemon.
put_conf "$PA_CONF" "default-server = unix:$SOCKET
autospawn = no"
put_conf "$ALSA_CONF" 'pcm.!default {
    type pulse
    hint { show on description "PulseAudio default (sink loop, source loop.monitor)" }
}
ctl.!default { type pulse }
pcm.loop_sink {
    type pulse
    device "loop"
    hint { show on description "Artoo loopback: null sink (play here)" }
}
pcm.loop_monitor {
    type pulse
    device "loop.monitor"
    hint { show on description "Artoo loopback: monitor of the sink (record here)" }
}'

# --- 3. already up? --------------------------------------------------------------------
if [ -f "$PIDFILE" ]; then
  pid=$(cat "$PIDFILE")
  if is_pulse "$pid" && answers; then
    has_loop || die "pulseaudio pid $pid is running without sink 'loop'; run teardown.sh first"
    say "already running (pid $pid, socket $SOCKET, $(pa list short sinks | awk '$2=="loop"{print $4" "$5" "$6}'))"
    exit 0
  fi
  say "removing stale pid file (pid $pid is not our pulseaudio)"
  rm -f "$PIDFILE"
fi
answers && die "a PulseAudio server that this script did not start answers on $SOCKET"

# --- 4. start the daemon ---------------------------------------------------------------
pid=
started_ok=0
undo() {  # on failure: stop only what this run started, remove only our config
  [ "$started_ok" = 1 ] && return
  if is_pulse "$pid"; then kill -TERM "$pid" 2>/dev/null || true; fi
  rm -f "$PIDFILE"
  for f in "$PA_CONF" "$ALSA_CONF"; do grep -qsF "$MARK" "$f" && rm -f "$f"; done
  echo "artoo loopback: setup failed; log: $LOG" >&2
}
trap undo EXIT

mkdir -p "$RUNTIME"; chmod 700 "$RUNTIME"; rm -f "$SOCKET"
: > "$LOG"
# Foreground daemon in its own session (so our PID file holds its real PID); -n: no
# default.pa, we load exactly the two modules we need. Running as root prints a warning
# that is harmless here.
PULSE_RUNTIME_PATH=$RUNTIME setsid pulseaudio --daemonize=no -n --exit-idle-time=-1 \
  --use-pid-file=no --log-target=stderr --disallow-exit --no-cpu-limit \
  -L "module-native-protocol-unix socket=$SOCKET auth-anonymous=1" \
  -L "module-null-sink sink_name=loop rate=$RATE channels=1 sink_properties=device.description=Artoo-loopback" \
  </dev/null >>"$LOG" 2>&1 &
pid=$!
echo "$pid" > "$PIDFILE"

for _ in $(seq 1 100); do   # up to 10 s
  answers && break
  kill -0 "$pid" 2>/dev/null || { tail -n 20 "$LOG" >&2; die "pulseaudio exited during startup"; }
  sleep 0.1
done
answers || die "pulseaudio did not answer on $SOCKET within 10 s"
has_loop || { grep -E '^E:' "$LOG" >&2 || true; die "null sink 'loop' was not created"; }
pa set-default-sink loop || die "pactl set-default-sink loop failed"
pa set-default-source loop.monitor || die "pactl set-default-source loop.monitor failed"

# --- 5. prove the ALSA side (what PortAudio uses) reaches the daemon, both ways ---------
for dev in default loop_sink; do
  timeout 10 aplay -q -D "$dev" -f S16_LE -r "$RATE" -c 1 -s 1600 /dev/zero 2>>"$LOG" \
    || die "ALSA playback on '$dev' failed (see $LOG)"
done
for dev in default loop_monitor; do
  timeout 10 arecord -q -D "$dev" -f S16_LE -r "$RATE" -c 1 -s 1600 /dev/null 2>>"$LOG" \
    || die "ALSA capture on '$dev' failed (see $LOG)"
done

started_ok=1
say "started pulseaudio pid $pid; sink loop @ $RATE Hz (default), source loop.monitor (default)"
say "PortAudio/ALSA devices: loop_sink (play), loop_monitor (record), default, pulse"
