"""artoo-tx: send text over the air (or into a WAV file).

    artoo-tx "<STOP> go"                  play one message on the default speaker
    artoo-tx hello "<LEFT> 90"            two messages, --gap seconds apart
    echo "<STOP> go" | artoo-tx -         one message per line of standard input
    artoo-tx --out m.wav "<STOP> go"      write 16 kHz PCM16 instead of playing
    artoo-tx --id 1 --to 2 "<GOTO> bay 3" from robot 1 to robot 2 (default: broadcast)
    artoo-tx --profile fast "<GO> 3"      speak 2x faster (30 ms chips; quiet, near rooms)
    artoo-tx --fec 3 "<STOP>"             strongest error correction (slower on the air)
    artoo-tx --list-commands              the <CMD> tokens, one per line (--json: an array)
    artoo-tx --id 1 --to 2 --reliable --device sink --listen monitor "<GOTO> bay 3"
                                          wait for robot 2's acknowledgement, retry up to
                                          --retries times; exit 3 if none came

Reliable sends (edge_runtime/link.py): the message goes out when the air
(heard on --listen) is free, then robot 2 must acknowledge its sequence
number within a few seconds (artoo-rx --id 2 --ack-device ...); without an
ACK it is sent again, identical, with a growing random backoff. --listen
without --reliable only listens before talking. With --json a status line
per message goes to stdout: {"text", "to", "seq", "tries", "acknowledged",
"latency_s", "reliable"}. Broadcasts are never acknowledged: --reliable
needs --to.

Every message gets a new sequence number from a small state file per sender
id ($ARTOO_STATE_DIR, else ~/.local/state/artoo), so sending the same text
twice delivers it twice. FEC levels: 1 light (shortest), 2 default, 3 strong
(about 2x the air time of the payload, for noise at -10 dB and long echoes).

Speaking-rate profiles (--profile): fast 30 ms chips and FEC 1, the most
symbols a second, for near, quiet rooms; normal (default) 60 ms chips and
FEC 2; robust speaks each segment three times at normal's chip (a third of
the rate; receivers average the copies, for -10 dB noise and long echoes).
--fec overrides the profile's level. Receivers are told nothing, but their
models must decode the profile's chip: the default models decode all three
(fast chips by stretched reads), as does models/multirate, which reads them
plainly at 1.4-1.5x the receive cost; a profile the models cannot
decode is refused (exit 2).

Text rule: `<CMD>` tokens (e.g. <STOP>, <LEFT>) are matched case-insensitively,
letters are case-folded, accents are stripped (é -> e), whitespace runs become
one space; any other character outside the vocabulary is an error that names
it. Exit status: 0 sent (with --reliable: acknowledged), 2 bad usage or
input (nothing is sent when a command-line message is bad; with `-` a bad
line is reported and skipped), 3 a reliable message was never acknowledged.
"""
from __future__ import annotations

import argparse
import logging
import os
import select
import sys
import time
from typing import Iterator

import numpy as np

from . import audio_io
from . import framing, profiles
from .playlock import PlayLock
from .cli_common import (ArgumentParser, CliError, add_common_args, add_link_args, load_bundle,
                         load_key, one_line, positive_float, robot_id, run_main, setup_logging)
from .config import AUDIO
from .vocab import VocabError

PROG = "artoo-tx"
log = logging.getLogger(PROG)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Send text messages over the Artoo acoustic link.",
                       epilog=__doc__.split("\n", 1)[1],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("text", nargs="*", metavar="TEXT",
                   help="message(s) to send; '-' reads one message per line from stdin")
    p.add_argument("--gap", type=positive_float("--gap", 0.0, 600.0), default=0.5,
                   metavar="SECONDS", help="silence between messages (default 0.5)")
    p.add_argument("--device", metavar="NAME",
                   help="output device: case-insensitive substring of its name, or its index")
    p.add_argument("--out", metavar="FILE.wav",
                   help="write all messages (16 kHz PCM16) to this file instead of playing")
    p.add_argument("--volume", type=positive_float("--volume", 0.0, 1.0), default=1.0,
                   metavar="0..1", help="scale of the generated waveform, whose peaks are at 0.9 "
                                        "(default 1.0 = as generated)")
    p.add_argument("--to", type=robot_id("--to"), default=None, metavar="N",
                   help="destination robot id 0..62 (default: broadcast to all)")
    p.add_argument("--profile", choices=list(profiles.PROFILES), default=profiles.DEFAULT_PROFILE,
                   help="speaking rate: fast (30 ms chips), normal (60 ms, default) or robust "
                        "(normal chips, every segment 3 times); the models must decode it "
                        "(the default models and models/multirate decode all three)")
    p.add_argument("--fec", type=int, choices=framing.LEVELS, default=None,
                   help=f"error-correction level: 1 light, 2 default, 3 strong (default {framing.DEFAULT_LEVEL})")
    p.add_argument("--pack", action="store_true",
                   help="send long prose packed (an arithmetic code of the text: about 0.6 of the "
                        "tokens) when that is shorter; for quiet air only, since packed symbols "
                        "are read worse in rooms and loud noise. Every receiver reads it")
    p.add_argument("--reliable", action="store_true",
                   help="wait for the destination's acknowledgement and retransmit (needs --to "
                        "and --listen)")
    p.add_argument("--listen", metavar="NAME",
                   help="input device to listen on (listen-before-talk, acknowledgements): "
                        "substring of its name, or its index")
    p.add_argument("--retries", type=int, default=3, metavar="N",
                   help="retransmissions after the first try, with --reliable (default 3)")
    p.add_argument("--lock", metavar="FILE",
                   help="hold an exclusive lock on FILE while playing each message, so that "
                        "several artoo-tx on one speaker never play over each other (the "
                        "transmit socket uses /var/lib/artoo/tx.lock)")
    p.add_argument("--idle-timeout", type=positive_float("--idle-timeout", 0.001), default=None,
                   metavar="S", help="with '-': stop reading standard input after S seconds "
                                     "without a new line (default: until end of input)")
    p.add_argument("--json", action="store_true",
                   help="with --listen: one JSON status line per message on stdout; "
                        "with --list-commands: one JSON array")
    p.add_argument("--list-commands", action="store_true",
                   help="print the command tokens (<STOP>, <GO>, ...), one per line, and exit")
    add_link_args(p)
    p.add_argument("--gl-iters", type=int, default=None, metavar="N",
                   help=f"Griffin-Lim iterations (default: the models' artoo.json, {AUDIO.gl_iters} for the shipped ones)")
    add_common_args(p)
    return p


RULE = ("allowed: letters a-z (case and accents are folded), digits, space, "
        "punctuation .,!?-:;'\"()/@#_+ and <CMD> tokens such as <STOP>")


def _encode(text: str, fec: int = framing.DEFAULT_LEVEL,
            profile: profiles.Profile = profiles.get()) -> list[int]:
    """Tokenise and check that the message can be framed (length) without
    touching the sequence state."""
    from .transmitter import Transmitter

    try:
        ids = Transmitter.encode(text)
        framing.frame_message(ids, 0, level=fec, max_tokens=profile.max_segment_tokens)
        return ids
    except VocabError as e:
        rule = f" ({RULE})" if "outside the Artoo vocabulary" in str(e) else ""
        raise CliError(f"{e}{rule}") from e
    except ValueError as e:
        raise CliError(str(e)) from e


MAX_LINE_BYTES = 64 * 1024      # far above the longest message (a few thousand characters)


def _stdin_lines(idle_s: float | None) -> Iterator[str]:
    """The lines of stdin as they arrive (a socket connection may stay open),
    ending after ``idle_s`` without a new line. A line longer than
    MAX_LINE_BYTES is yielded cut short, so that it is reported as too long
    and the reader never holds more than that."""
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, OSError, ValueError):   # not a real file (tests: StringIO)
        yield from (line.rstrip("\r\n") for line in sys.stdin)
        return
    buf = b""
    skipping = False
    while True:
        # select(), not epoll: it also takes a regular file (`artoo-tx - < f`)
        if idle_s is not None and not select.select([fd], [], [], idle_s)[0]:
            log.info("no input for %.1f s; done", idle_s)
            break
        data = os.read(fd, 65536)
        if not data:
            break
        buf += data
        while True:
            nl = buf.find(b"\n")
            if nl < 0:
                break
            line, buf = buf[:nl], buf[nl + 1:]
            if skipping:
                skipping = False
                continue
            yield line.decode("utf-8", "replace").rstrip("\r")
        if len(buf) > MAX_LINE_BYTES and not skipping:
            yield buf[:MAX_LINE_BYTES].decode("utf-8", "replace")   # too long: reported
            buf, skipping = b"", True
        elif skipping:
            buf = b""
    if buf and not skipping:
        yield buf.decode("utf-8", "replace").rstrip("\r")


def _messages(texts: list[str], idle_s: float | None = None) -> Iterator[tuple[str, str]]:
    """(label, text) in command-line order; '-' expands to the lines of stdin."""
    for i, t in enumerate(texts):
        if t != "-":
            yield f"message {i + 1}", t
            continue
        for n, line in enumerate(_stdin_lines(idle_s), 1):
            if line.strip():
                yield f"stdin line {n}", line


def _main(argv: list[str] | None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    setup_logging(PROG, a.verbose)
    if a.list_devices:
        print(audio_io.format_device_list("output"))
        return 0
    if a.list_commands:
        from .vocab import COMMANDS

        tokens = [f"<{c}>" for c in COMMANDS]
        if a.json:
            import json

            print(json.dumps(tokens))
        else:
            print("\n".join(tokens))
        return 0
    if not a.text:
        p.error("no message given (pass TEXT, or '-' to read standard input)")
    if a.text.count("-") > 1:
        p.error("'-' (standard input) may be given only once")
    if (a.gl_iters is not None and a.gl_iters < 1) or a.threads < 1:
        p.error("--gl-iters and --threads must be >= 1")
    a.profile = profiles.get(a.profile)
    if a.fec is None:
        a.fec = a.profile.fec
    if a.reliable and a.to is None:
        p.error("--reliable needs --to (broadcasts are never acknowledged)")
    if a.reliable and a.listen is None:
        p.error("--reliable needs --listen MIC (to hear the acknowledgement)")
    if a.listen is not None and a.out is not None:
        p.error("--listen and --out exclude each other")
    if not 0 <= a.retries <= 20:
        p.error("--retries must be 0..20")
    if a.idle_timeout is not None and "-" not in a.text:
        p.error("--idle-timeout applies to '-' (standard input) only")
    if a.lock is not None and a.out is not None:
        p.error("--lock and --out exclude each other (nothing is played)")
    # Check every command-line message before sending anything.
    for i, t in enumerate(a.text):
        if t != "-":
            try:
                _encode(t, a.fec, a.profile)
            except CliError as e:
                where = f"message {i + 1}: " if len(a.text) > 1 else ""
                raise CliError(f"{where}{one_line(e)}") from e
    if a.out is not None:
        audio_io.check_writable(a.out)          # before the models load and the synthesis
    device = None
    if a.out is None and a.device:
        device = audio_io.find_device(a.device, kind="output")
    from .transmitter import Transmitter

    key = load_key(a.key)
    try:
        lock = PlayLock(a.lock)
    except OSError as e:
        raise CliError(str(e)) from e
    if a.listen is not None:
        return _send_listening(a, key, lock)
    try:
        tx = Transmitter(bundle=load_bundle(a.models, a.threads, roles=("tts",)), gl_iters=a.gl_iters,
                         sender=0 if a.id is None else a.id, fec=a.fec, key=key, profile=a.profile,
                         pack=a.pack)
    except profiles.ProfileError as e:
        raise CliError(str(e)) from e
    sr = tx.sample_rate
    gap = np.zeros(int(round(a.gap * sr)), np.float32)
    parts: list[np.ndarray] = []
    sent = bad = 0
    for label, text in _messages(a.text, a.idle_timeout):
        try:
            ids = _encode(text, a.fec, a.profile)
        except CliError as e:
            print(f"{PROG}: error: {label}: {one_line(e)}", file=sys.stderr)
            bad += 1
            continue
        t0 = time.monotonic()
        wav = tx.synthesize_ids(ids, to=a.to) * np.float32(a.volume)
        log.info("%s: %d tokens, seq %d, %.2f s of audio (synthesised in %.2f s)", label, len(ids),
                 tx.last_seq, len(wav) / sr, time.monotonic() - t0)
        if a.out is not None:
            if parts:
                parts.append(gap)
            parts.append(wav)
        else:
            if sent and a.gap > 0:
                time.sleep(a.gap)
            with lock:
                underflows = audio_io.play(wav, device=device, sample_rate=sr)
            if underflows:
                log.warning("%s: %d output underflow(s) during playback", label, underflows)
        sent += 1
    if a.out is not None:
        if not parts:
            raise CliError("no message to write")
        audio_io.write_wav(a.out, np.concatenate(parts), sr)
        log.info("wrote %s (%d message(s), %.2f s)", a.out, sent,
                 sum(len(x) for x in parts) / sr)
    elif sent == 0 and bad == 0:
        raise CliError("no message on standard input")
    return 2 if bad else 0


EXIT_NO_ACK = 3


def _send_listening(a: argparse.Namespace, key, lock: PlayLock) -> int:
    """--listen: every message through the link (listen-before-talk, ACKs)."""
    import json

    from .link import DeliveryError, Link

    audio_io.find_device(a.listen, kind="input")          # unknown device: exit 2
    try:
        link = Link(0 if a.id is None else a.id, mic=a.listen, speaker=a.device, key=key,
                    fec=a.fec, profile=a.profile, retries=a.retries, bundle=load_bundle(a.models, a.threads),
                    volume=a.volume, ack=False, play=lock.wrap(audio_io.play), pack=a.pack)
    except profiles.ProfileError as e:
        raise CliError(str(e)) from e
    failed = bad = sent = 0
    try:
        for label, text in _messages(a.text, a.idle_timeout):
            try:
                _encode(text, a.fec, a.profile)
            except CliError as e:
                print(f"{PROG}: error: {label}: {one_line(e)}", file=sys.stderr)
                bad += 1
                continue
            try:
                rep = link.send(text, to=a.to, reliable=a.reliable)
            except DeliveryError as e:
                rep = e.report
                failed += 1
                print(f"{PROG}: {label}: {e}", file=sys.stderr)
            sent += 1
            log.info("%s: seq %d, %d tries, acknowledged %s, %.2f s", label, rep.seq, rep.tries,
                     rep.acknowledged, rep.latency_s or 0.0)
            if a.json:
                print(json.dumps({"text": text, **rep.to_dict()}), flush=True)
    finally:
        link.close()
    if sent == 0 and bad == 0:
        raise CliError("no message on standard input")
    return EXIT_NO_ACK if failed else 2 if bad else 0


def main(argv: list[str] | None = None) -> int:
    return run_main(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
