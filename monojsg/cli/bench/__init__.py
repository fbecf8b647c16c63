"""``monojsg bench …``: the benchmark commands (argument parsing; the benchmarks are in monojsg.bench)."""
