"""The paper's own numbers, shown as ``_paper:_`` rows beside ours (their
bold removed). Keys are experiments; inside, system keys (``ggwave`` for the
GGWave row the paper reports, drawn under ``ggwave_fastest``) or, for e6,
condition names."""
from __future__ import annotations

# The paper's message lengths (tab:scalability columns); also --lengths' default.
LENGTHS = [5, 10, 20, 40, 60, 100, 200, 500, 1000]

PAPER = {
    "e1": {  # tab:noise, columns -10 -5 0 5 10 clean
        "artoo_tts_wav": ("Artoo Co-trained", [38.4, 21.7, 8.3, 3.1, 2.2, 0.4]),
        "artoo_untrained": ("Artoo Untrained", [100, 100, 100, 99.7, 98.2, 99.1]),
        "ggwave": ("GGWave (silent drop = 100%)", [100, 100, 28.3, 12.1, 0.0, 0.0]),
        "whisper_tiny": ("Whisper + gTTS", [89.2, 64.5, 35.8, 7.6, 5.4, 0.1]),
    },
    "e2": {  # tab:multinoise, Gaussian pink brown (+ real: not in the paper)
        "artoo_tts_wav": ("Artoo Co-trained", [2.1, 4.8, 2.6, None]),
        "artoo_untrained": ("Artoo Untrained", [100, 99.8, 99.6, None]),
        "ggwave": ("GGWave", [9.2, 14.7, 8.5, None]),
        "whisper_tiny": ("Whisper + gTTS", [7.9, 9.2, 8.6, None]),
    },
    "e3": {  # tab:e2e: CER WER EM latency(ms)
        "artoo_tts_wav": ("Artoo Co-trained", [3.1, 8.4, 72, 13]),
        "artoo_untrained": ("Artoo Untrained", [100, 100, 0, 12.7]),
        "ggwave": ("GGWave", [12.1, None, 91, 147.97]),
        "whisper_tiny": ("Whisper + gTTS", [7.6, 9.3, 68, 394.72]),
    },
    "e4": {  # tab:scalability
        "artoo_tts_wav": ("Artoo Co-trained", [1.8, 2.4, 3.1, 4.3, 4.7, 3.8, 3.5, 3.3, 3.4]),
        "artoo_untrained": ("Artoo Untrained", [99.8, 97.4, 99.1, 100.0, 100.0, 99.7, 98.8, 99.9, 97.2]),
        "ggwave": ("GGWave", [0.0, 4.2, 12.1, 14.0, 21.6, 13.7, None, None, None]),
        "whisper_tiny": ("Whisper + gTTS", [98.5, 30.1, 25.9, 7.4, 6.5, 5.2, 6.7, 6.8, 7.2]),
    },
    "e5": {  # tab:ablation: CER EM
        "artoo_ps_wav": (1.8, 86), "ps_detached": (3.4, 71), "artoo_tts_mel": (0.4, 94),
        "artoo_tts_wav": (0.6, 91), "detached_tts_mel": (42.1, 3), "detached_tts_wav": (56.8, 1),
    },
    "e6": {  # tab:channel: TTS_WAV PS_WAV
        "mixed_5": (3.1, 8.7), "mixed_0": (8.3, 22.4), "reverb": (1.4, 18.6), "reverb_rt60": (1.4, 18.6),
        "clip_0.5": (2.1, 31.2), "drift_1pct": (1.8, 14.9), "combined": (12.6, 54.3),
    },
    "e7": {  # tab:latency: params, size, latency
        "artoo_tts_wav": ("Artoo Co-trained", "2.1 M", "8.4 MB (fp32), ~2.1 MB (int8)", "12 ms"),
        "artoo_untrained": ("Artoo Untrained", "2.1 M", "8.4 MB", "11.4 ms"),
        "whisper_tiny": ("Whisper + gTTS", "39 M", "150 MB", "342 ms (gTTS network round-trip)"),
        "ggwave": ("GGWave", "---", "<1 MB", "106 ms"),
    },
}
