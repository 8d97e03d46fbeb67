"""Rate versus robustness: every Artoo profile and every audible GGWave
protocol on the same axes, the same messages and the same noise.

    python benchmarks/rate_robustness.py [--n 60] [--snrs 5,0,-5] [--plot docs/plots/rate_vs_robustness.png]

x: symbols per second over all air time (benchmarks/rates.py, 8-16-symbol
messages, half uniformly random payloads). y: exact-match delivery in mixed
noise (white + pink + brown) at each SNR, active signal power over noise
power. Artoo: a stream of the messages through the real Receiver
(benchmarks/streams.py). GGWave: each message alone through its own decoder
(exporter/baselines/ggwave_link.py), with the same SNR definition; it is
given the message boundaries, so its figure is, if anything, flattered.
Wrong-valid is counted for both.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from benchmarks import rates as R  # noqa: E402
from benchmarks import streams as S  # noqa: E402
from edge_runtime import profiles, vocab  # noqa: E402
from edge_runtime.config import AUDIO  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402


def artoo_rows(bundle, msgs: list[list[int]], snrs: list[float], seed: int) -> list[dict]:
    from edge_runtime import Transmitter

    rows = []
    n_sym = sum(map(len, msgs))
    for name in profiles.PROFILES:
        tx = Transmitter(bundle=bundle, profile=name, seq_store=SeqStore(persist=False, start=0))
        secs = sum(R.artoo_seconds(tx, m) for m in msgs)
        synth = S.Synth(tx)
        em, wrong = {}, {}
        for snr in snrs:
            cond = S.Condition(f"mixed_{snr:g}dB", snr_db=snr)
            r = S.run_condition(bundle, synth, msgs, cond, seed)
            em[snr], wrong[snr] = r["em_rate"], r["wrong_valid"]
        rows.append(dict(link=f"artoo-{name}", symbols_per_s=n_sym / secs, em=em, wrong_valid=wrong))
    return rows


def ggwave_rows(msgs: list[list[int]], snrs: list[float], seed: int) -> list[dict]:
    from exporter import channel as ch
    from exporter.baselines.ggwave_link import PROTOCOLS, GGWaveLink

    rows = []
    n_sym = sum(map(len, msgs))
    for proto in PROTOCOLS:
        gg = GGWaveLink(proto)
        texts = [R.ggwave_text(m) for m in msgs]
        wavs = [gg.transmit(t) for t in texts]
        secs = sum(len(w) for w in wavs) / AUDIO.sample_rate
        em, wrong = {}, {}
        for snr in snrs:
            rng = np.random.default_rng([seed, int(snr * 10) + 1000, len(proto)])
            ok = bad = 0
            for t, w in zip(texts, wavs):
                pad = np.zeros(int(0.3 * AUDIO.sample_rate), np.float32)
                x = np.concatenate([pad, w, pad])
                y = ch.add_noise(x, snr, "mixed", rng, ref_power=ch.active_power(w))
                got = gg.receive(y)
                ok += got == t
                bad += got is not None and got != t
            em[snr], wrong[snr] = ok / len(texts), bad
        rows.append(dict(link=f"ggwave-{proto}", symbols_per_s=n_sym / secs, em=em, wrong_valid=wrong))
    return rows


def plot(rows: list[dict], snrs: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(snrs), figsize=(4.2 * len(snrs), 3.6), sharey=True)
    for ax, snr in zip(np.atleast_1d(axes), snrs):
        for r in rows:
            artoo = r["link"].startswith("artoo")
            ax.scatter(r["symbols_per_s"], 100 * r["em"][snr], marker="o" if artoo else "s",
                       color="tab:blue" if artoo else "tab:orange", s=50)
            ax.annotate(r["link"].split("-", 1)[1], (r["symbols_per_s"], 100 * r["em"][snr]),
                        textcoords="offset points", xytext=(5, 4), fontsize=8)
        ax.set_title(f"mixed noise {snr:g} dB")
        ax.set_xlabel("symbols / s (all air time)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("exact-match delivery (%)")
    fig.suptitle("Rate vs robustness: Artoo profiles (circles) and GGWave protocols (squares)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rate_robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--snrs", default="5,0,-5", help="comma-separated SNRs in dB (default 5,0,-5)")
    ap.add_argument("--models", default=None)
    ap.add_argument("--plot", type=Path, default=None, help="write the figure here (PNG)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    snrs = [float(v) for v in a.snrs.split(",")]
    msgs = R.short_messages(a.n, a.seed)
    bundle = S.load_bundle(a.models)
    rows = artoo_rows(bundle, msgs, snrs, a.seed)
    from exporter.baselines.ggwave_link import ggwave_available

    if ggwave_available():
        rows += ggwave_rows(msgs, snrs, a.seed)
    print(f"{len(msgs)} messages of 8-16 symbols, half uniformly random payloads, seed {a.seed}")
    hdr = f"{'link':<16} {'symbols/s':>9}  " + "  ".join(f"{f'EM {s:g} dB':>10}" for s in snrs) + "  wrong valid"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['link']:<16} {r['symbols_per_s']:>9.2f}  " +
              "  ".join(f"{100 * r['em'][s]:>9.1f}%" for s in snrs) +
              f"  {sum(r['wrong_valid'].values())}")
    if a.plot:
        plot(rows, snrs, a.plot)
        print(f"wrote {a.plot}")
    if a.json:
        a.json.write_text(json.dumps(dict(n=len(msgs), seed=a.seed, snrs=snrs, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
