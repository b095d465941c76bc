# radius_neighbors' running count + search (cumsum, then a searchsorted per row) in int32 vs
# int16, over the PointNet++ sa1 / sa2 / sa3 shapes of 16 cells (320 objects). Both compiled in
# one process, timed alternately (ROUNDS rounds), results checked equal.
#   python benchmarks/results/radius_count/search.py [ROUNDS]
import sys, time
import jax, jax.numpy as jnp, numpy as np

rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 30
rng = np.random.default_rng(0)
for m, q, n in [(320, 128, 256), (320, 64, 128), (320, 32, 64)]:
    inside = jnp.asarray(rng.uniform(size=(m, q, n)) < 0.3)
    steps = {}
    for dt in (jnp.int32, jnp.int16):
        ks = jnp.arange(1, 33, dtype=dt)
        f = lambda x, dt=dt, ks=ks: jax.vmap(lambda row: jnp.searchsorted(row, ks, side="left", method="scan"))(
            jnp.cumsum(x.astype(dt), -1).reshape(-1, n))
        steps[dt.__name__] = jax.jit(f).lower(inside).compile()
    outs = [np.asarray(s(inside)) for s in steps.values()]
    assert all((o == outs[0]).all() for o in outs)
    times = {k: [] for k in steps}
    for _ in range(rounds):
        for k, s in steps.items():
            t = time.perf_counter(); jax.block_until_ready(s(inside)); times[k].append(time.perf_counter() - t)
    for k, ts in times.items():
        print((m, q, n), k, "min %.2f median %.2f ms" % (1e3 * min(ts), 1e3 * np.median(ts)), flush=True)
