#!/usr/bin/env bash
# Stops the PulseAudio daemon started by tests/audio_loopback/setup.sh (found via its
# PID file, checked to really be pulseaudio) and removes the config files setup wrote
# (only files carrying setup's marker line). Idempotent; safe to run when nothing is up.
set -euo pipefail

RUN_DIR=${ARTOO_LOOPBACK_DIR:-/tmp/artoo-audio-loopback}
RUNTIME=$RUN_DIR/pulse
SOCKET=$RUNTIME/native
PIDFILE=$RUN_DIR/pulseaudio.pid
MARK="# written by artoo tests/audio_loopback/setup.sh; removed by teardown.sh"
CONFS=(/etc/pulse/client.conf.d/90-artoo-loopback.conf /etc/alsa/conf.d/90-artoo-loopback.conf)

say() { echo "artoo loopback teardown: $*"; }
[ "$(id -u)" -eq 0 ] || { echo "artoo loopback teardown: ERROR: run as root" >&2; exit 1; }
rc=0

if [ -f "$PIDFILE" ]; then
  pid=$(cat "$PIDFILE")
  if [ "$(cat /proc/"$pid"/comm 2>/dev/null)" = pulseaudio ]; then
    kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 1 50); do [ -d /proc/"$pid" ] || break; sleep 0.1; done
    if [ -d /proc/"$pid" ]; then
      say "pid $pid still alive 5 s after SIGTERM; sending SIGKILL"
      kill -KILL "$pid" 2>/dev/null || true
      sleep 0.3
    fi
    if [ "$(cat /proc/"$pid"/comm 2>/dev/null)" = pulseaudio ]; then
      echo "artoo loopback teardown: ERROR: pulseaudio pid $pid did not stop" >&2; rc=1
    else
      say "stopped pulseaudio pid $pid"
    fi
  else
    say "pid file names $pid, which is not a running pulseaudio; nothing to stop"
  fi
  [ $rc -eq 0 ] && rm -f "$PIDFILE"
else
  say "not running (no $PIDFILE)"
fi

for f in "${CONFS[@]}"; do
  if [ -f "$f" ] && grep -qF "$MARK" "$f"; then rm -f "$f"; say "removed $f"; fi
done

if [ -S "$SOCKET" ] && command -v pactl >/dev/null \
   && PULSE_SERVER=unix:$SOCKET timeout 3 pactl info >/dev/null 2>&1; then
  echo "artoo loopback teardown: WARNING: a server without our PID file still answers on $SOCKET; left it alone" >&2
  rc=1
elif [ $rc -eq 0 ]; then
  rm -rf "$RUNTIME"
fi
exit $rc
