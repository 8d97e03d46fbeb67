"""Regenerate the recorded test WAVs in tests/recordings/ and their manifest.

    python tests/recordings/make_recordings.py [--models DIR] [--only NAME,...] [--check-only]

Every file is 16 kHz mono PCM16 and holds a few Artoo transmissions made by the
real Transmitter with the models in --models (default: the shipped models/),
then passed through one of:

* the project's audio loopback: a real PulseAudio server with a null sink
  (``bash tests/audio_loopback/setup.sh``): played on the output device
  matching "sink", recorded from the input device matching "monitor", in this
  process (PortAudio, 16 kHz);
* a measured room (``data/realdata/rir``) and real noise
  (``data/realdata/noise``) at a stated SNR (active-signal power over
  noise power, ``exporter.channel.active_power``, measured after the room);
* both: the room and noise rendered first, then played through the loopback.

The manifest (tests/recordings/manifest.json) lists per file: the messages it
contains, in order; the condition; the realdata sources used (path, excerpt,
origin, licence, attribution); duration and sha256; and which models made it.
After writing, every file is decoded with the same models (the Receiver, fed in
0.1 s chunks) and the result printed; tests/test_recordings.py asserts it.

Run it again whenever the shipped models change (the TTS changes the audio).
realdata is used for testing and evaluation only, never for training.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks import streams as S  # noqa: E402
from edge_runtime import audio_io  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402

SR = AUDIO.sample_rate
MANIFEST = HERE / "manifest.json"
GAP_S = 0.8
LEAD_S, TAIL_S = 0.6, 1.0
LOOPBACK = "PulseAudio null sink 'loop' (tests/audio_loopback/setup.sh): played on device 'sink', recorded on 'monitor'"


@dataclass
class Spec:
    name: str
    messages: list[str]
    condition: str
    loopback: bool = False
    rir: str | list[str] | None = None  # realdata path, or one per message
    noise: str | None = None            # realdata path
    noise_start_s: float = 0.0
    snr_db: float | None = None
    drift: float = 0.0
    clip: float | None = None
    # hard=True: a condition the models are known to miss in part. Required
    # are then only the messages that decoded when the file was made (a
    # ratchet: they must keep decoding; the others may start to); nothing
    # else may ever be valid. Otherwise every message is required.
    hard: bool = False

    def rirs(self) -> list[str | None]:
        if isinstance(self.rir, list):
            assert len(self.rir) == len(self.messages)
            return list(self.rir)
        return [self.rir] * len(self.messages)


AUDITORIUM = "rir/rir_openair_arthur_sykes_rymer_auditorium_W.wav"
SPECS = [
    Spec("loopback_clean",
         ["<STOP> go", "<ACK> 42", "<GOTO> bay 3"],
         "played and recorded through the PulseAudio loopback, no noise", loopback=True),
    Spec("loopback_two_segments",
         ["the quick brown fox jumps over the lazy dog, then <GOTO> 42 and <STOP>"],
         "a 55-token message (2 segments, reassembled) through the PulseAudio loopback",
         loopback=True),
    Spec("loopback_cafe_10dB",
         ["<STATUS> rover: <OK>", "battery is low, please return soon", "<WAIT> 5 s"],
         "restaurant babble at 10 dB, mixed digitally, then through the PulseAudio loopback",
         loopback=True, noise="noise/noise_blanket_coffee_shop.wav", noise_start_s=2.0, snr_db=10.0),
    Spec("auditorium_dishes_10dB",
         ["<GRAB> cup", "<LEFT> 90 deg", "send the map to base"],
         "measured auditorium (T20 0.36 s) + kitchen noise at 10 dB",
         rir=AUDITORIUM, noise="noise/noise_gsc_doing_the_dishes.wav", noise_start_s=5.0, snr_db=10.0),
    Spec("auditorium_boat_loopback_10dB",
         ["<FOLLOW> scout", "<DROP> box at dock"],
         "measured auditorium (T20 0.36 s) + boat noise at 10 dB, then through the PulseAudio loopback",
         loopback=True, rir=AUDITORIUM, noise="noise/noise_blanket_boat.wav", noise_start_s=10.0,
         snr_db=10.0),
    Spec("drift_clip_wind_10dB",
         ["<EMERG> <STOP> all", "<HOME>", "meet me at the north door"],
         "receiver clock +1.5 %, speaker hard-clipped at 0.3, outdoor wind at 10 dB",
         noise="noise/noise_blanket_wind.wav", noise_start_s=1.0, snr_db=10.0, drift=0.015, clip=0.3),
    Spec("rooms_hard_typing_10dB",
         ["<SCAN> zone a", "<ERROR> 17: valve", "<YES>", "<LIFT> crate 2 m"],
         "hard: one message each through the measured studio live room (T20 0.23 s), seminar "
         "room (0.63 s), church (1.24 s) and concert hall (1.78 s), + keyboard typing at 10 dB",
         rir=["rir/rir_openair_genesis6_studio_live_room_W.wav", "rir/rir_seminar_clap.wav",
              "rir/rir_openair_st_margarets_church_W.wav", "rir/rir_openair_jack_lyons_hall_W.wav"],
         noise="noise/noise_max_typing.wav", noise_start_s=0.5, snr_db=10.0, hard=True),
]


# ----------------------------------------------------------------------------- rendering
def _excerpt(rel: str, start_s: float, n: int) -> tuple[np.ndarray, list[float]]:
    x = S.load_noise(rel)
    a = int(round(start_s * SR)) % len(x)
    reps = -(-(a + n) // len(x))
    y = np.tile(x, reps)[a: a + n] if reps > 1 else x[a: a + n]
    return np.asarray(y, np.float32), [round(a / SR, 3), round((a + n) / SR, 3)]


def render(spec: Spec, tx) -> tuple[np.ndarray, dict]:
    """Transmissions (0.8 s apart) -> speaker clip -> room (each transmission
    scaled back to its dry active power) -> clock drift -> noise at the SNR."""
    from exporter import channel as ch

    pieces = []
    pos = int(LEAD_S * SR)
    for text, rir in zip(spec.messages, spec.rirs()):
        w = tx.synthesize(text)
        dry_len = len(w)
        if spec.clip is not None:
            w = ch.hard_clip(w, spec.clip)
        if rir:
            dry = ch.active_power(w)
            w = S.fftconv(w, S.load_rir(rir))
            w = w * np.float32(np.sqrt(dry / max(ch.active_power(w), 1e-20)))
        pieces.append((pos, w))
        pos += dry_len + int(GAP_S * SR)
    n = pos - int(GAP_S * SR) + int(TAIL_S * SR)     # the last reverb tail is cut at TAIL_S
    x = np.zeros(n, np.float32)
    for p, w in pieces:
        w = w[: n - p]
        x[p: p + len(w)] += w
    info: dict = {}
    if spec.drift:
        x = ch.drift(x, spec.drift)
    if spec.noise:
        noise, span = _excerpt(spec.noise, spec.noise_start_s, len(x))
        info["noise_excerpt_s"] = span
        ps = ch.active_power(x)
        x = x + noise * np.float32(np.sqrt(ps / 10 ** (spec.snr_db / 10)))
    peak = float(np.max(np.abs(x)))
    if peak > 0.95:                      # headroom for PCM16 / the loopback
        x = x * np.float32(0.9 / peak)
    return x.astype(np.float32), info


def loopback_status() -> str | None:
    try:
        names = [d["name"] for d in audio_io.list_devices(None)]
        audio_io.find_device("sink", "output")
        audio_io.find_device("monitor", "input")
    except audio_io.AudioIOError as e:
        return str(e)
    return None if names else "no audio devices"


def record_loopback(x: np.ndarray, tries: int = 8) -> np.ndarray:
    """Play x on 'sink' and record it from 'monitor' (one process, PortAudio);
    a take with an underflow or overflow (a glitch: busy CPU) is retaken."""
    err: Exception | None = None
    for k in range(tries):
        try:
            return _record_once(x)
        except RuntimeError as e:
            err = e
            print(f"  loopback take {k + 1}: {e}; again", file=sys.stderr)
            time.sleep(0.5)
    raise RuntimeError(f"loopback: no clean take in {tries} tries ({err})")


def _record_once(x: np.ndarray) -> np.ndarray:
    ring = audio_io.RingBuffer(int((len(x) / SR + 10) * SR))
    dev_in = audio_io.find_device("monitor", "input")
    dev_out = audio_io.find_device("sink", "output")
    with audio_io.open_input_stream(dev_in, SR, 320, ring):
        if not ring.wait(1, timeout=5.0):
            raise RuntimeError("no audio callback from the monitor within 5 s")
        time.sleep(0.3)
        ring.clear()
        underflows = audio_io.play(x, device=dev_out, sample_rate=SR)
        time.sleep(0.6)
        rec = ring.read_available()
    if underflows or ring.overflows:
        raise RuntimeError(f"loopback: {underflows} underflows, {ring.overflows} overflows")
    loud = np.flatnonzero(np.abs(rec) > 1e-4)
    if loud.size == 0:
        raise RuntimeError("loopback recorded silence")
    a = max(0, int(loud[0]) - int(0.3 * SR))
    b = min(len(rec), int(loud[-1]) + int(0.5 * SR))
    return rec[a:b].astype(np.float32)


def decode(wav: np.ndarray, bundle) -> list[dict]:
    from edge_runtime import Receiver

    rx = Receiver(bundle=bundle)
    got = [dict(text=r.text, valid=r.valid, start_s=round(r.start_s, 2)) for r in S.receive(rx, wav)]
    return sorted(got, key=lambda g: g["start_s"])     # stream order, not emission order


_OPENAIR = "www.openairlib.net (OpenAIR, University of York)"
_CCBY4 = "CC BY 4.0 (https://creativecommons.org/licenses/by/4.0/)"
# Credits for the CC-BY material (from data/realdata/licenses/ and manifest.json).
CREDITS = {
    "rir/rir_openair_genesis6_studio_live_room_W.wav":
        f'"Genesis 6 Studio Live Room" impulse response by {_OPENAIR}, '
        f"https://www.openair.hosted.york.ac.uk/?page_id=483, {_CCBY4}",
    "rir/rir_openair_arthur_sykes_rymer_auditorium_W.wav":
        f'"Arthur Sykes Rymer Auditorium" impulse response by {_OPENAIR}, '
        f"https://www.openair.hosted.york.ac.uk/?page_id=425, {_CCBY4}",
    "rir/rir_openair_st_margarets_church_W.wav":
        f'"St. Margaret\'s Church" impulse response by {_OPENAIR}, AudioLab University of York, '
        f"www.ncem.co.uk, https://www.openair.hosted.york.ac.uk/?page_id=702, {_CCBY4}",
    "rir/rir_openair_jack_lyons_hall_W.wav":
        f'"Jack Lyons Hall" impulse response by {_OPENAIR}, Audiolab University of York, Alex Duffell, '
        f"Aishwarya Sridhar, Zhong Li, https://www.openair.hosted.york.ac.uk/?page_id=571, {_CCBY4}",
    "noise/noise_gsc_doing_the_dishes.wav":
        f'"doing_the_dishes.wav", background noise of the Speech Commands dataset (Google), {_CCBY4}',
    "noise/noise_gsc_exercise_bike.wav":
        f'"exercise_bike.wav", background noise of the Speech Commands dataset (Google), {_CCBY4}',
    "noise/noise_blanket_city.wav": "\"City\" by gezortenplotz (freesound 44796), edited by Porrumentzio "
                                    "for Blanket, CC BY",
    "noise/noise_blanket_train.wav": "\"Train\" by SDLx (freesound 259988), CC BY 3.0",
    "noise/noise_max_car_engine.wav": "car engine by InspectorJ (freesound 345558), CC BY",
    "noise/noise_max_rain.wav": "rain by InspectorJ (freesound 401275), CC BY",
}


def source_entry(rel: str, meta: dict, **extra) -> dict:
    e = meta.get(rel, {})
    lic = e.get("license", "?")
    attribution = None
    if "CC-BY" in lic.replace(" ", "-").upper():
        attribution = (f"{CREDITS.get(rel) or e.get('source', '?')}; via {e.get('source', '?')}; "
                       f"converted to 16 kHz mono by data/realdata/{rel}; scaled and mixed here")
    d = dict(path=f"data/realdata/{rel}", what=e.get("what"), source=e.get("source"), license=lic)
    if attribution:
        d["attribution"] = attribution
    d.update(extra)
    return d


def _rel(p) -> str:
    try:
        return str(Path(p).resolve().relative_to(REPO))
    except ValueError:
        return str(p)


def check(messages: list[str], required: list[str], valid: list[str]) -> bool:
    """The test's rule: valid messages are sent ones, in order, each at most
    once, and include every required one."""
    it = iter(messages)
    in_order = all(any(v == m for m in it) for v in valid)
    return in_order and set(required) <= set(valid)


def readme(manifest: dict) -> str:
    """tests/recordings/README.md: what each file is, and the attributions."""
    m = manifest.get("models") or {}
    L = ["# Recorded test transmissions", "",
         "Generated by `python tests/recordings/make_recordings.py` (see its docstring) with the models "
         f"of checkpoint step {m.get('checkpoint_step')} (sha256 {str(m.get('checkpoint_sha256'))[:12]}…). "
         "16 kHz mono PCM16. `tests/test_recordings.py` asserts that the required messages (bold) "
         "arrive valid, in order, once each, and that nothing else is valid. `manifest.json` has "
         "the details (excerpts, hashes).", "",
         "| file | seconds | condition | messages (required ones in bold) |", "|---|---|---|---|"]
    for e in manifest["files"]:
        msgs = "; ".join((f"**`{t}`**" if t in e["required"] else f"`{t}`")
                         for t in e["messages"]).replace("|", "\\|")
        L.append(f"| {e['file']} | {e['seconds']:.1f} | {e['condition']} | {msgs} |")
    L += ["", "## Sources and licences", "",
          "Material from `data/realdata` (used for testing and evaluation only, never for training):", ""]
    seen = {}
    for e in manifest["files"]:
        for s in e["sources"]:
            seen.setdefault(s["path"], (s, []))[1].append(e["file"])
    for path, (s, files) in seen.items():
        line = f"- `{path}` ({s.get('what')}): {s.get('source')}; licence **{s['license']}**"
        if s.get("attribution"):
            line += " (attribution required: credited here and in manifest.json)"
        L.append(line + f". Used in: {', '.join(files)}.")
    L += ["", "Files without realdata sources contain only Artoo transmissions (this project, MIT).", ""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=None, help="models directory (default: models/)")
    ap.add_argument("--only", default=None, help="comma-separated names to regenerate")
    ap.add_argument("--check-only", action="store_true", help="decode the existing files only")
    a = ap.parse_args(argv)
    from edge_runtime import Transmitter
    from edge_runtime.inference import ModelBundle

    bundle = ModelBundle.load(a.models, threads=1)
    mf = bundle.manifest
    old = json.loads(MANIFEST.read_text()) if MANIFEST.exists() else {"files": []}
    entries = {e["file"]: e for e in old.get("files", [])}
    only = set(a.only.split(",")) if a.only else None
    meta = S.realdata_manifest()
    from edge_runtime.seqstate import SeqStore

    tx = Transmitter(bundle=bundle, seq_store=SeqStore(persist=False, start=0))  # reproducible audio
    ok_all = True
    if not a.check_only:
        need_loop = any(s.loopback and (only is None or s.name in only) for s in SPECS)
        why = loopback_status() if need_loop else None
        if why:
            print(f"loopback not available ({why}); run `bash tests/audio_loopback/setup.sh` as root",
                  file=sys.stderr)
            return 2
    for spec in SPECS:
        fname = f"{spec.name}.wav"
        path = HERE / fname
        if a.check_only or (only is not None and spec.name not in only):
            if fname in entries and path.exists():
                e = entries[fname]
                got = decode(audio_io.load_wav(path), bundle)
                ok = check(e["messages"], e["required"], [g["text"] for g in got if g["valid"]])
                ok_all &= ok
                print(f"{fname}: {'OK ' if ok else 'BAD'} {got}")
            continue
        x, info = render(spec, tx)
        if spec.loopback:
            x = record_loopback(x)
        audio_io.write_wav(path, x, SR)
        wav = audio_io.load_wav(path)
        got = decode(wav, bundle)
        valid = [g["text"] for g in got if g["valid"]]
        required = [m for m in spec.messages if m in valid] if spec.hard else list(spec.messages)
        ok = check(spec.messages, required, valid)
        ok_all &= ok
        print(f"{fname}: {len(wav) / SR:.2f} s, {path.stat().st_size / 1e3:.0f} kB, "
              f"{'OK ' if ok else 'BAD'} decoded {got}")
        sources = []
        for rir in dict.fromkeys(r for r in spec.rirs() if r):
            sources.append(source_entry(rir, meta, role="room impulse response"))
        if spec.noise:
            sources.append(source_entry(spec.noise, meta, role="noise",
                                        excerpt_s=info.get("noise_excerpt_s")))
        entries[fname] = dict(
            file=fname, messages=list(spec.messages), required=required,
            required_rule=("hard condition: required are the messages that decoded when the file "
                           "was made; the others may or may not arrive, nothing else may be valid"
                           if spec.hard else "every message must arrive valid, in order, once"),
            condition=spec.condition,
            path=(LOOPBACK if spec.loopback else "rendered digitally (benchmarks.streams / exporter.channel)"),
            channel=dict(loopback=spec.loopback, rir=spec.rir, noise=spec.noise, snr_db=spec.snr_db,
                         drift=spec.drift, hard_clip=spec.clip),
            sources=sources, seconds=round(len(wav) / SR, 3),
            sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
            decoded_when_made=got)
    names = [f"{s.name}.wav" for s in SPECS]
    for stale in sorted(set(p.name for p in HERE.glob("*.wav")) - set(names)):
        print(f"warning: {stale} is not made by this script (remove it)", file=sys.stderr)
    ck = mf.get("checkpoint") or {}
    graphs = (mf.get("graphs") or {}).get(bundle.variant, {})
    manifest = dict(
        format="artoo-recordings", format_version=1,
        about=("Artoo transmissions (16 kHz mono PCM16) with the messages each contains, in order; "
               "tests/test_recordings.py asserts that exactly these arrive valid. "
               "Regenerate with: python tests/recordings/make_recordings.py"),
        models=dict(dir=_rel(bundle.models_dir), variant=bundle.variant, checkpoint_step=ck.get("step"),
                    checkpoint_sha256=ck.get("sha256"),
                    tts_sha256=(graphs.get("tts") or {}).get("sha256"),
                    asr_sha256=(graphs.get("asr") or {}).get("sha256")) if not a.check_only
        else old.get("models"),
        licenses=("Recordings made from data/realdata keep their sources' licences; "
                  "CC-BY sources are attributed in each file's 'sources'. Used for testing "
                  "and evaluation only, never for training."),
        files=[entries[n] for n in names if n in entries])
    if not a.check_only:
        MANIFEST.write_text(json.dumps(manifest, indent=1, ensure_ascii=False) + "\n")
        (HERE / "README.md").write_text(readme(manifest))
        total = sum((HERE / n).stat().st_size for n in names if (HERE / n).exists())
        print(f"wrote {MANIFEST} ({len(manifest['files'])} files, {total / 1e6:.2f} MB of WAV)")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
