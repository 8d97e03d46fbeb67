"""artoo-rx: listen for Artoo messages and print one line per message.

    artoo-rx                              default microphone, plain text lines
    artoo-rx --device usb --json          JSON lines (text, tokens, valid, start_s, end_s,
                                          confidence, snr_db, segments, from, to, seq,
                                          authenticated, corrected, reason)
    artoo-rx --id 2 --accept-from 1,5     only messages to robot 2 (or broadcast) from 1 or 5
    artoo-rx --key /etc/artoo/key         refuse unsigned, forged and replayed messages
    artoo-rx --input rec.wav              decode a recording (any rate/channels)
    arecord -f S16_LE -r 16000 -t wav | artoo-rx --input -
                                          decode standard input as it arrives (a WAV
                                          header; FLAC and Ogg need a file)
    arecord -f S16_LE -r 48000 -t raw | artoo-rx --input - --raw-rate 48000
                                          headerless s16le PCM (--raw-channels N)
    artoo-rx --id 2 --device monitor --ack-device sink
                                          acknowledge every message addressed to robot 2
                                          (artoo-tx --reliable waits for it)
    artoo-rx --exec /usr/local/bin/robot-command
                                          run a command per valid message, the
                                          message JSON on its standard input
    artoo-rx --exec 'printf "%s\n" "$ARTOO_TEXT" >> inbox'
                                          the text in an environment variable
                                          (quote it: it is what a stranger said)

--exec hooks run one at a time in arrival order, each in its own process
group, killed after --exec-timeout (default 10 s). Their output goes to the
log (stderr), never into the message stream. Environment: ARTOO_TEXT,
ARTOO_FROM, ARTOO_TO ("" = broadcast), ARTOO_SEQ, ARTOO_AUTHENTICATED (1/0);
stdin: the message JSON line. Up to --exec-queue hooks wait; beyond that a live
receiver logs an ERROR naming the message and does not run its hook (the
message is still printed), while --input waits. At exit the running hook is
killed; with --input every queued hook runs first.

Runs until Ctrl-C / SIGTERM (clean exit 0) or the end of --input. Detections
that fail their checks, and messages refused by --key (reason "bad tag",
"replay", "not authenticated"), are hidden unless --show-invalid (plain lines
are then prefixed "[INVALID] "). The same transmission heard twice within
10 s is delivered once; the same text sent twice is two messages. A lost input device is reopened with exponential
backoff (0.5 s .. 10 s); input overflows are logged and counted, never fatal.
Exit status 2: bad usage or input (missing/corrupt WAV, unknown device,
missing models).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import threading
from typing import Any

import numpy as np

from . import audio_io, hooks
from .cli_common import (ArgumentParser, CliError, add_common_args, add_link_args, id_list,
                         load_bundle, load_key, positive_float, run_main, setup_logging)
from .config import AUDIO

PROG = "artoo-rx"
log = logging.getLogger(PROG)

SR = AUDIO.sample_rate
CHUNK_S = 0.1
RING_S = 10.0
STDIN_BLOCK = 2048         # frames per read of --input -: a pipe's audio is decoded as it comes


def parse_gain(s: str) -> float:
    """--input-gain: a linear factor ("1.0" = unchanged, as in deploy/artoo.toml)
    or decibels with a dB suffix ("6dB", "-3 dB")."""
    t = str(s).strip().lower().replace(" ", "")
    try:
        g = 10.0 ** (float(t[:-2]) / 20.0) if t.endswith("db") else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--input-gain must be a factor (e.g. 2.0) or decibels (e.g. 6dB), got {s!r}") from None
    if not (g > 0 and np.isfinite(g)):
        raise argparse.ArgumentTypeError(f"--input-gain must be > 0, got {s!r}")
    return g


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Receive messages over the Artoo acoustic link.",
                       epilog=__doc__.split("\n", 1)[1],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--device", metavar="NAME",
                     help="input device: case-insensitive substring of its name, or its index")
    src.add_argument("--input", metavar="FILE.wav",
                     help="decode an audio file instead of listening; '-': standard input "
                          "(WAV or raw PCM with --raw-rate), read as it arrives")
    p.add_argument("--raw-rate", type=int, metavar="HZ", default=None,
                   help="the --input has no header: signed 16-bit little-endian PCM "
                        "(arecord -f S16_LE -t raw) at HZ")
    p.add_argument("--raw-channels", type=int, metavar="N", default=1,
                   help="with --raw-rate: interleaved channels (default 1; averaged)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--show-invalid", action="store_true",
                   help="also print detections that failed their CRC (valid: false)")
    p.add_argument("--exec", metavar="CMD", dest="exec_cmd",
                   help="shell command run for every valid message, message JSON on stdin")
    p.add_argument("--exec-timeout", type=positive_float("--exec-timeout", 0.001), metavar="S",
                   default=hooks.DEFAULT_TIMEOUT_S,
                   help=f"kill a hook's process group after S seconds "
                        f"(default {hooks.DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--exec-queue", type=int, default=hooks.DEFAULT_QUEUE, metavar="N",
                   help=f"hooks that may wait (default {hooks.DEFAULT_QUEUE})")
    add_link_args(p)
    p.add_argument("--ack-device", metavar="NAME",
                   help="acknowledge messages addressed to --id on this output device "
                        "(listen-before-talk; substring of its name, or its index)")
    p.add_argument("--accept-from", type=id_list("--accept-from"), default=None, metavar="IDS",
                   help="only deliver messages from these sender ids (comma-separated)")
    p.add_argument("--input-gain", type=parse_gain, default=1.0, metavar="GAIN",
                   help="gain applied to the input: factor (1.0 = unchanged) or e.g. '6dB'")
    add_common_args(p)
    return p


# ---------------------------------------------------------------------------- output
class Output:
    """Prints messages and hands valid ones to the --exec hook runner.
    ``wait_for_hooks`` (a recording): a full hook queue makes the caller wait
    instead of refusing the hook."""

    def __init__(self, as_json: bool, show_invalid: bool, exec_cmd: str | None,
                 exec_timeout_s: float = hooks.DEFAULT_TIMEOUT_S,
                 exec_queue: int = hooks.DEFAULT_QUEUE, wait_for_hooks: bool = False) -> None:
        self.as_json, self.show_invalid = as_json, show_invalid
        self.hooks = hooks.HookRunner(exec_cmd, exec_timeout_s, exec_queue) if exec_cmd else None
        self.wait_for_hooks = wait_for_hooks
        self.printed = 0
        self.broken = False

    def emit(self, msgs: list) -> None:
        for m in msgs:
            if getattr(m, "ack", None) is not None:
                log.info("ACK from %s for seq %s", m.sender, m.ack)   # link control, not a message
                continue
            if m.valid:
                log.info("message from %s seq %s: %r (%.2f-%.2f s, confidence %.2f, SNR %s dB)",
                         m.sender, m.seq, m.text, m.start_s, m.end_s, m.confidence,
                         "?" if m.snr_db is None else f"{m.snr_db:.1f}")
            else:
                log.info("invalid at %.2f s (%s): %r", m.start_s, m.reason, m.text)
            if m.valid or self.show_invalid:
                line = m.to_json() if self.as_json else (m.text if m.valid else f"[INVALID] {m.text}")
                self._print(line)
            if m.valid and self.hooks is not None:
                self.hooks.submit(m, block=self.wait_for_hooks)

    def _print(self, line: str) -> None:
        if self.broken:
            return
        try:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()
            self.printed += 1
        except BrokenPipeError:
            self.broken = True
            log.warning("standard output closed; not printing further messages")
            try:
                sys.stdout = open(os.devnull, "w")
            except OSError:
                pass

    def close(self) -> None:
        """End the hooks: a recording's queued hooks all run first; a live
        receiver's running hook is killed."""
        if self.hooks is not None:
            if self.wait_for_hooks and self.hooks.pending:
                log.info("waiting for %d queued --exec hook(s)", self.hooks.pending)
            self.hooks.close(drain=self.wait_for_hooks)
            log.info("--exec: %s", json.dumps(self.hooks.stats))


# ---------------------------------------------------------------------------- signals
class StopFlag:
    """SIGINT/SIGTERM set the flag (the loop ends within one chunk); a second
    signal interrupts at once."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._old: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        log.info("signal %d: stopping", signum)
        self.event.set()

    def __enter__(self) -> "StopFlag":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


# ---------------------------------------------------------------------------- sources
def run_file(blocks: Any, rx: Any, out: Output, stop: StopFlag, gain: float) -> None:
    """Decode a recording: ``blocks`` (audio_io.iter_audio, or one array) are
    fed in CHUNK_S pieces, as from a microphone; memory stays bounded."""
    if isinstance(blocks, np.ndarray):
        blocks = [blocks]
    step = int(CHUNK_S * SR)
    carry = np.zeros(0, np.float32)
    for block in blocks:
        wav = np.concatenate([carry, block * np.float32(gain) if gain != 1.0 else block])
        n = len(wav) // step * step           # whole chunks; the rest waits for the next block
        for i in range(0, n, step):
            if stop.is_set():
                break
            out.emit(rx.feed(wav[i : i + step]))
        carry = wav[n:]
        if stop.is_set():
            break
    if carry.size and not stop.is_set():
        out.emit(rx.feed(carry))
    out.emit(rx.flush())


def prefetch(blocks: Any, stop: StopFlag, depth: int = 8) -> Any:
    """``blocks`` read in a helper thread (at most ``depth`` ahead), so that a
    stop signal is seen while a pipe's writer is silent: a read blocked in
    libsndfile would hold the signal handler until data or end of input."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    end = object()

    def work() -> None:
        try:
            for b in blocks:
                q.put(b)
        except BaseException as e:  # noqa: BLE001 - re-raised in the reader
            q.put(e)
        else:
            q.put(end)

    threading.Thread(target=work, name="artoo-rx-stdin", daemon=True).start()
    while not stop.is_set():
        try:
            item = q.get(timeout=0.1)
        except queue.Empty:
            continue
        if item is end:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def run_live(device: str | None, rx: Any, out: Output, stop: StopFlag, gain: float,
             open_stream: Any = None, refresh: bool = True) -> None:
    """Capture until stopped (audio_io.Microphone: reopen, backoff, stall
    detection, overflow accounting). ``open_stream(device, ring)`` (tests)
    returns a start-able stream; default audio_io.open_input_stream.
    ``refresh``: re-scan PortAudio's devices before reopening a lost one
    (False while another stream, the ACK speaker, may be open)."""
    mic = audio_io.Microphone(device, SR, CHUNK_S, open_stream=open_stream, refresh=refresh,
                              stop=stop.event, ring_s=RING_S)
    try:
        for x in mic:
            if isinstance(x, audio_io.Gap):
                out.emit(x.apply(rx))
            else:
                out.emit(rx.feed(x * np.float32(gain) if gain != 1.0 else x))
    finally:
        mic.close()
        rx.stats["overflows"] += mic.input_overflows
    out.emit(rx.flush())


class AckingReceiver:
    """--ack-device: the Receiver inside a :class:`edge_runtime.link.LinkCore`
    that acknowledges what is addressed to us; same feed/flush/skip/stats
    interface as the Receiver, so the capture loop is unchanged. Returns every
    message the receiver reported (the link's ACKs included, for the log)."""

    def __init__(self, core: Any, speaker: Any) -> None:
        from .link import Playout

        self.core, self.speaker = core, speaker
        self._playout = Playout(core, speaker, CHUNK_S)

    @property
    def stats(self) -> dict:
        return self.core.rx.stats        # the capture loop counts overflows into it

    def feed(self, chunk: np.ndarray) -> list:
        self.core.hear(chunk)
        self._playout.step()
        return list(self.core.heard)

    def flush(self) -> list:
        return self.core.rx.flush()

    def skip(self, n_samples: int, overflow: bool = True) -> list:
        return self.core.rx.skip(n_samples, overflow)


# ---------------------------------------------------------------------------- main
def _main(argv: list[str] | None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    setup_logging(PROG, a.verbose)
    if a.list_devices:
        print(audio_io.format_device_list("input"))
        return 0
    if a.threads < 1:
        p.error("--threads must be >= 1")
    if a.exec_queue < 1:
        p.error("--exec-queue must be >= 1")
    key = load_key(a.key)                         # bad key file: exit 2 before the audio
    if a.input is None and (a.raw_rate is not None or a.raw_channels != 1):
        p.error("--raw-rate and --raw-channels describe an --input")
    if a.raw_rate is None and a.raw_channels != 1:
        p.error("--raw-channels needs --raw-rate")
    wav = None
    if a.input == "-":                         # bad header: exit 2 before loading models
        if sys.stdin.isatty():
            p.error("--input -: standard input is a terminal; pipe audio into it")
        try:
            wav = audio_io.iter_audio(sys.stdin.buffer, SR, STDIN_BLOCK, name="standard input",
                                      raw_rate=a.raw_rate, raw_channels=a.raw_channels)
        except audio_io.AudioIOError as e:
            hint = ("; standard input takes WAV (FLAC and Ogg need a file), or headerless "
                    "PCM with --raw-rate HZ"
                    if a.raw_rate is None and "cannot read as audio" in str(e) else "")
            raise CliError(f"{e}{hint}") from e
    elif a.input is not None:
        wav = audio_io.iter_audio(a.input, SR, raw_rate=a.raw_rate, raw_channels=a.raw_channels)
    elif a.device:
        audio_io.find_device(a.device, kind="input")   # unknown device: exit 2
    if a.ack_device is not None:
        if a.id is None:
            p.error("--ack-device needs --id (the robot whose messages to acknowledge)")
        if a.input is not None:
            p.error("--ack-device and --input exclude each other")
        audio_io.find_device(a.ack_device, kind="output")
    # The signal handlers go in before the (slow) model load: SIGTERM during
    # start-up is a clean stop too.
    with StopFlag() as stop:
        from .receiver import Receiver

        replay = None
        if key is not None:
            from .seqstate import state_dir

            replay = str(state_dir() / f"replay-{'any' if a.id is None else a.id}.json")
        # the receiver needs only the ASR; acknowledging also speaks
        bundle = load_bundle(a.models, a.threads,
                             roles=("asr",) if a.ack_device is None else ("tts", "asr"))
        rx = Receiver(bundle=bundle, my_id=a.id,
                      accept_from=a.accept_from, key=key, replay_state=replay)
        out = Output(a.json, a.show_invalid, a.exec_cmd, a.exec_timeout, a.exec_queue,
                     wait_for_hooks=a.input is not None)
        speaker = None
        if a.ack_device is not None:
            from .link import LinkCore, Speaker
            from .transmitter import Transmitter

            speaker = Speaker(audio_io.find_device(a.ack_device, kind="output"))
            rx = AckingReceiver(LinkCore(Transmitter(bundle=bundle, sender=a.id, key=key), rx),
                                speaker)
        try:
            if wav is not None:
                run_file(prefetch(wav, stop) if a.input == "-" else wav, rx, out, stop,
                         a.input_gain)
            else:
                run_live(a.device, rx, out, stop, a.input_gain, refresh=speaker is None)
        finally:
            out.close()
            if speaker is not None:
                speaker.close(wait_s=2.0)
                log.info("link: %s", json.dumps(rx.core.stats))
            log.info("stats: %s", json.dumps(rx.stats))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
