"""Print every message heard on a microphone, one line each, until Ctrl-C.

    python examples/receive_from_microphone.py                   # the default input
    python examples/receive_from_microphone.py --device monitor  # part of its name, or index

A lost device is reopened (audio_io.Microphone); what it missed arrives as
Gap events, which the receiver skips. Its counterpart: examples/send.py.
"""
import argparse
import sys

from edge_runtime import Receiver
from edge_runtime.audio_io import Gap, Microphone

p = argparse.ArgumentParser(description="Print the Artoo messages heard on a microphone.")
p.add_argument("--device", help="input device: part of its name, or its index")
p.add_argument("--id", type=int, help="this robot's id: only messages to it (or broadcast)")
args = p.parse_args()

rx = Receiver(my_id=args.id)                   # the ONNX models: models/ or $ARTOO_MODELS
try:
    with Microphone(args.device, rx.sample_rate) as mic:
        for i, x in enumerate(mic):            # 0.1 s chunks of float32 audio, or a Gap
            if i == 0:                         # said once audio flows, not when the device opens
                print(f"listening on {args.device or 'the default input'} (Ctrl-C to stop)", file=sys.stderr)
            for msg in x.apply(rx) if isinstance(x, Gap) else rx.feed(x):
                if msg.valid and msg.ack is None:   # not a failed one, nor a link ACK
                    print(msg.text, flush=True)
except KeyboardInterrupt:
    pass
