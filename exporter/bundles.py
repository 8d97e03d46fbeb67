"""Model back-ends with the edge runtime's ModelBundle interface
(`tts_mel(ids) -> (T, 40)`, `asr_logits(mel) -> (T', 128)` log-probs), so the
evaluation can drive the real Transmitter/Receiver with a torch checkpoint,
a random-weight ablation, or the shipped ONNX graphs alike."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from edge_runtime import mel as mel_mod
from edge_runtime import synth

from .models import ASR, TTS, ASRConfig, TTSConfig


class TorchBundle:
    """A checkpoint (or random weights) behind the ModelBundle interface."""

    def __init__(self, tts: TTS | None, asr: ASR, name: str = "torch"):
        self.tts = tts.eval() if tts is not None else None
        self.asr = asr.eval()
        self.name = name

    @classmethod
    def from_checkpoint(cls, path: str | Path, name: str | None = None) -> "TorchBundle":
        st = torch.load(path, map_location="cpu", weights_only=False)
        tts = None
        if st.get("tts") is not None:
            tts = TTS(TTSConfig(**st["tts_cfg"])) if "tts_cfg" in st else TTS()
            tts.load_state_dict(st["tts"])
        asr = ASR(ASRConfig(**st["asr_cfg"])) if "asr_cfg" in st else ASR()
        asr.load_state_dict(st["asr"])
        return cls(tts, asr, name or Path(path).stem)

    @classmethod
    def untrained(cls, seed: int = 0) -> "TorchBundle":
        torch.manual_seed(seed)
        return cls(TTS(), ASR(), "untrained")

    @torch.no_grad()
    def tts_mel(self, ids: Sequence[int], length_scale: float = 1.0) -> np.ndarray:
        if self.tts is None:
            raise RuntimeError(f"{self.name} has no TTS")
        m, _, _ = self.tts(torch.tensor([list(ids)], dtype=torch.long), length_scale=float(length_scale))
        return m[0].numpy()

    @torch.no_grad()
    def asr_logits(self, m: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[None]
        return torch.log_softmax(self.asr(x)[0], dim=-1).numpy()


class PSTransmitBundle:
    """The procedural synthesizer as the 'TTS' (its mel; the Transmitter vocodes
    it) — used only where a PS mel is wanted; PS_WAV paths use synth directly."""

    def __init__(self, asr_bundle):
        self.asr_bundle = asr_bundle

    def tts_mel(self, ids: Sequence[int], length_scale: float = 1.0) -> np.ndarray:
        if length_scale != 1.0:
            raise ValueError("the procedural synthesizer speaks one chip length (length_scale 1)")
        return mel_mod.logmel(mel_mod.normalize_rms(synth.synthesize(ids)))[: len(ids) * 6]

    def asr_logits(self, m: np.ndarray) -> np.ndarray:
        return self.asr_bundle.asr_logits(m)
