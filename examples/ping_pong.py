"""Two robots on one air: robot 1 pings, robot 2 answers every ping with a pong.

    python examples/ping_pong.py 2 &          # robot 2: answers
    python examples/ping_pong.py 1            # robot 1: five pings, each acknowledged

Defaults to the headless loopback's devices ("monitor" to listen, "sink" to
speak; tests/audio_loopback/setup.sh), where both robots share one null sink.
"""
import sys

from edge_runtime.link import DeliveryError, Link

me = int(sys.argv[1])
with Link(id=me, mic="monitor", speaker="sink") as link:
    if me == 2:
        for msg in link.messages():                      # each message once
            print(f"robot 2 heard {msg.text!r} from {msg.sender}", flush=True)
            if msg.text.startswith("ping"):
                link.send("pong" + msg.text[4:], to=msg.sender, reliable=True)
    else:
        for k in range(5):
            try:
                rep = link.send(f"ping {k}", to=2, reliable=True)
                print(f"ping {k}: acknowledged after {rep.tries} tries, {rep.latency_s:.1f} s")
            except DeliveryError as e:
                print(f"ping {k}: {e}")
            for msg in link.messages(timeout=15.0):       # the pong
                print(f"robot 1 heard {msg.text!r}")
                break
