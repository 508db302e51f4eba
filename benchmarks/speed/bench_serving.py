"""What serving adds: `act` over the loopback websocket against the in-process NoloPolicy, and
throughput with 8 sessions at once on one core (the measurement lives in nolo.serving.latency,
so an installed nolo can run it too: `python -m nolo.serving.latency RUN`).

    .venv/bin/python benchmarks/speed/bench_serving.py RUN_OR_BUNDLE [--size 224] [--steps 200] [--sessions 8]

Numbers and the machine they were measured on: docs/serving.md.
"""

from nolo.serving.latency import main

if __name__ == "__main__":
    raise SystemExit(main())
