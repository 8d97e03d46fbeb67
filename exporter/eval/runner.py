"""Runs the jobs: each system transmits each message once (long messages are
not cached), receives it through each condition with a channel seeded per
(condition, message, segment); keeps one record per message and aggregates
the records of a cell (corpus-level CER / WER, EM, drops, timing)."""
from __future__ import annotations

import sys
import time
import traceback
import zlib
from typing import Any

import numpy as np

from edge_runtime import vocab

from ..metrics import edit_distance
from .adapters import Tx, Unsendable
from .conditions import Cond
from .plan import Job


def aggregate(recs: list[dict | None]) -> dict:
    """One cell from its per-message records (None: not sent)."""
    recs = [r for r in recs if r is not None]
    if not recs:
        return {"n": 0}
    ref = sum(r["ref_len"] for r in recs)
    wref = sum(r["wref"] for r in recs)
    crc = [r["crc"] for r in recs if r.get("crc") is not None]
    out = {
        "n": len(recs),
        "cer": 100.0 * sum(r["edits"] for r in recs) / max(1, ref),
        "wer": 100.0 * sum(r["wedits"] for r in recs) / max(1, wref),
        "em": 100.0 * float(np.mean([r["em"] for r in recs])),
        "drop": 100.0 * float(np.mean([not r["returned"] for r in recs])),
        "wrong": 100.0 * float(np.mean([r["returned"] and not r["em"] for r in recs])),
        "crc_valid": 100.0 * float(np.mean(crc)) if crc else None,
        "enc_ms": 1e3 * float(np.mean([r["enc_s"] for r in recs])),
        "dec_ms": 1e3 * float(np.mean([r["dec_s"] for r in recs])),
        "audio_s": float(sum(r["audio_s"] for r in recs)),
        "chars": int(sum(r["chars"] for r in recs)),
    }
    plain = [r for r in recs if not r.get("cmd")]
    out["n_nocmd"] = len(plain)
    out["cer_nocmd"] = 100.0 * sum(r["edits"] for r in plain) / max(1, sum(r["ref_len"] for r in plain)) if plain else None
    out["latency_ms"] = out["enc_ms"] + out["dec_ms"]
    out["chars_per_s"] = out["chars"] / out["audio_s"] if out["audio_s"] > 0 else None
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()}


class Runner:
    """Records keyed (system, condition, message key); a system that raises is
    recorded in ``failed`` and skipped from then on, not fatal to the run."""

    def __init__(self, systems: dict[str, Any], seed: int, progress: bool = True):
        self.systems = systems
        self.seed = seed
        self.records: dict[tuple[str, str, str], dict] = {}
        self.failed: dict[str, str] = {}
        self.progress = progress
        self.seconds: dict[str, float] = {}

    def run(self, jobs: list[Job]) -> None:
        todo: dict[str, list[Job]] = {}
        units = set()
        for jb in jobs:
            todo.setdefault(jb.system, []).append(jb)
            units.update((jb.system, jb.cond.name, mk) for mk, _ in jb.msgs)
        bar = _bar(len(units), self.progress)
        try:
            for key, sys_jobs in todo.items():
                bar.set_postfix_str(key)
                t0 = time.time()
                self._run_system(key, sys_jobs, bar)
                self.seconds[key] = round(self.seconds.get(key, 0.0) + time.time() - t0, 1)
        finally:
            bar.close()

    def _run_system(self, key: str, jobs: list[Job], bar) -> None:
        sysobj = self.systems[key]
        cache: dict[str, Tx | Exception] = {}
        for jb in jobs:
            for mk, ids in jb.msgs:
                rk = (key, jb.cond.name, mk)
                if rk in self.records:
                    continue
                if key in self.failed:
                    bar.update(1)
                    continue
                try:
                    self.records[rk] = self._one(sysobj, jb.cond, mk, ids, cache)
                except Exception as e:  # a broken system is reported, not fatal
                    self.failed[key] = f"{type(e).__name__}: {e}"
                    print(f"\n[artoo-eval] {key} failed: {self.failed[key]}\n{traceback.format_exc(limit=3)}", file=sys.stderr)
                bar.update(1)

    def _one(self, sysobj, cond: Cond, mk: str, ids: list[int], cache: dict) -> dict | None:
        tx = cache.get(mk)
        if tx is None:
            try:
                tx = sysobj.transmit(ids)
            except Unsendable as e:
                tx = e
            if not mk.startswith("L"):
                cache[mk] = tx
        if isinstance(tx, Exception):
            return None
        midx = int(mk.split(":")[-1])
        base = [self.seed, zlib.crc32(cond.name.encode()), zlib.crc32(mk.encode())]
        t0 = time.perf_counter()
        hyp, returned, extra = sysobj.receive(tx, cond, lambda k: np.random.default_rng(base + [k]), midx)
        dec = time.perf_counter() - t0
        ref = sysobj.reference(ids)
        rw, hw = vocab.decode(ref).split(), vocab.decode(hyp).split()
        return {
            "edits": edit_distance(ref, hyp), "ref_len": len(ref),
            "wedits": edit_distance(rw, hw), "wref": len(rw),
            "em": hyp == ref, "returned": bool(returned), "crc": extra.get("crc"),
            "enc_s": tx.enc_s, "dec_s": dec, "audio_s": tx.seconds, "chars": len(vocab.decode(ids)),
            "cmd": any(vocab.is_command(t) for t in ids),
            "hyp": extra.get("text", vocab.decode(hyp)),
        }

    def cell(self, jb: Job) -> dict:
        if jb.system in self.failed:
            return {"n": 0, "error": self.failed[jb.system]}
        recs = [self.records.get((jb.system, jb.cond.name, mk)) for mk, _ in jb.msgs]
        if all(r is None for r in recs):
            return {"n": 0, "skipped": "not sendable"}
        return aggregate(recs)


def collect(runner: Runner, jobs: list[Job]) -> dict:
    """{experiment: {system: {cell: aggregate}}}."""
    res: dict = {}
    for jb in jobs:
        res.setdefault(jb.exp, {}).setdefault(jb.system, {})[jb.cell or jb.cond.name] = runner.cell(jb)
    return res


def _bar(total: int, enabled: bool):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc="artoo-eval", unit="msg", file=sys.stderr, disable=not enabled,
                    mininterval=1.0, dynamic_ncols=True)
    except Exception:  # tqdm missing: a no-op bar
        class _B:
            def update(self, n=1): ...
            def set_postfix_str(self, s): ...
            def close(self): ...
        return _B()
