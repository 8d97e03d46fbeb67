"""Reliable delivery on a real shared air: three robot processes and a noise
player on the headless PulseAudio loopback (tests/audio_loopback/setup.sh).

Every robot plays into the null sink and hears its monitor, its own voice
included, as in a room; a fourth process plays real noise into the same sink.
Each robot sends ARTOO_LINK_PER_PAIR (default 10) messages to each of the
others with reliable=True, and keeps acknowledging until all are done.
Skipped when the loopback is not running.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.live

REPO = Path(__file__).resolve().parents[1]
PER_PAIR = int(os.environ.get("ARTOO_LINK_PER_PAIR", "10"))
ROBOTS = (1, 2, 3)

ROBOT = r"""
import json, logging, sys, threading, time
from pathlib import Path
from edge_runtime.link import DeliveryError, Link
from edge_runtime.seqstate import SeqStore

me, per_pair, out_dir = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
# what each robot sent, heard and acknowledged, for the test's failure messages
logging.basicConfig(filename=str(out_dir / f"robot-{me}.log"), level=logging.DEBUG,
                    format="%(created).2f %(name)s %(message)s")
others = [r for r in (1, 2, 3) if r != me]
got, sent = [], []
link = Link(id=me, mic="monitor", speaker="sink", seq_store=SeqStore(persist=False, start=16 * me))

def listen():
    for m in link.messages():
        got.append(dict(sender=m.sender, seq=m.seq, text=m.text, t=time.time(), start_s=m.start_s))
threading.Thread(target=listen, daemon=True).start()
(out_dir / f"ready-{me}").touch()
while not all((out_dir / f"ready-{r}").exists() for r in (1, 2, 3)):
    time.sleep(0.1)
for k in range(per_pair):
    for to in others:
        text = f"r{me} to {to} n{k}"
        try:
            rep = link.send(text, to=to, reliable=True)
        except DeliveryError as e:
            rep = e.report
        sent.append(dict(text=text, **rep.to_dict()))
(out_dir / f"done-{me}").touch()
deadline = time.time() + 120
while time.time() < deadline and not all((out_dir / f"done-{r}").exists() for r in (1, 2, 3)):
    time.sleep(0.2)
time.sleep(3.0)               # acknowledge the last retransmissions
link.close()
(out_dir / f"robot-{me}.json").write_text(json.dumps(dict(sent=sent, got=got, stats=link.core.stats)))
"""

NOISE = r"""
import sys
import numpy as np
from edge_runtime.audio_io import find_device, load_wav, play
x = load_wav(sys.argv[1])
rms = float(sys.argv[2])
x = x / (np.sqrt(np.mean(x ** 2)) + 1e-12) * rms
play(np.tile(x, 40), find_device("sink", "output"), 16000)
"""


def _story(out_dir: Path, sender: int, dest: int, seq: int) -> str:
    """What ``sender`` and ``dest`` logged about each other under ``seq`` mod 16
    (the seq as on the air), in time order: sends, ACKs, decodes, deliveries."""
    lines = []
    for me, peer in ((sender, dest), (dest, sender)):
        f = out_dir / f"robot-{me}.log"
        if not f.exists():
            continue
        for ln in f.read_text().splitlines():
            names_peer = re.search(rf"\b(from|to|by) {peer}\b", ln)
            if names_peer and any(int(x) % 16 == seq % 16 for x in re.findall(r"seq (\d+)", ln)):
                lines.append((ln.split(" ", 1)[0], f"robot {me}: {ln}"))
    return "\n".join(ln for _, ln in sorted(lines)[-80:])


def test_three_robots_reliable_on_shared_air(tmp_path, loopback):
    loopback()
    env = dict(os.environ, PYTHONPATH=str(REPO), ARTOO_STATE_DIR=str(tmp_path / "state"))
    noise_file = REPO / "data" / "realdata" / "noise" / "noise_blanket_city.wav"
    if not noise_file.exists():
        noise_file = next((REPO / "data" / "realdata" / "noise").glob("*.wav"))
    # city noise at RMS 0.02, about 14 dB under the token audio's RMS
    noise = subprocess.Popen([sys.executable, "-c", NOISE, str(noise_file), "0.02"], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [subprocess.Popen([sys.executable, "-c", ROBOT, str(r), str(PER_PAIR), str(tmp_path)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r in ROBOTS]
    t0 = time.time()
    try:
        for p in procs:
            _, err = p.communicate(timeout=60 + 40 * PER_PAIR * 2 * len(ROBOTS))
            assert p.returncode == 0, err[-2000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        noise.kill()
    res = {r: json.loads((tmp_path / f"robot-{r}.json").read_text()) for r in ROBOTS}
    sent = [(r, s) for r in ROBOTS for s in res[r]["sent"]]
    acked = [(r, s) for r, s in sent if s["acknowledged"]]
    # delivered more than once, out of order, acknowledged but not delivered
    for r in ROBOTS:
        texts = [g["text"] for g in res[r]["got"]]
        dups = [t for t, c in Counter(texts).items() if c > 1]
        assert not dups, f"robot {r} delivered more than once: {dups}"
        for sender in ROBOTS:
            order = [t for t in texts if t.startswith(f"r{sender} to {r} ")]
            idx = [int(t.rsplit("n", 1)[1]) for t in order]
            assert idx == sorted(idx), f"robot {r}: messages from {sender} out of order: {order}"
        unknown = [t for t in texts if t not in {s["text"] for _, s in sent}]
        assert not unknown, f"robot {r} delivered what nobody sent: {unknown}"
    for r, s in acked:
        assert s["text"] in [g["text"] for g in res[s["to"]]["got"]], (
            f"acknowledged, not delivered: {s}\n" + _story(tmp_path, r, s["to"], s["seq"]))
    lat = [s["latency_s"] for _, s in acked]
    tries = Counter(s["tries"] for _, s in acked)
    print(f"\n{len(acked)}/{len(sent)} acknowledged in {time.time() - t0:.0f} s; latency p50 "
          f"{np.median(lat):.2f} s p95 {np.percentile(lat, 95):.2f} s; tries {dict(sorted(tries.items()))}")
    # On this mild air nearly everything gets through within 4 tries (the
    # >= 99.5% target is measured by benchmarks/bench_link.py; a live run
    # also has PulseAudio's latency, which the lead-silence yield must absorb).
    assert len(acked) >= 0.9 * len(sent), f"only {len(acked)} of {len(sent)} acknowledged"
