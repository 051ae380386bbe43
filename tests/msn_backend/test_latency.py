import numpy as np

from msn_backend.graph.latency import LatencySketch


def test_quantiles_are_within_one_percent_in_fixed_memory():
    rng = np.random.default_rng(0)
    values = rng.lognormal(mean=np.log(5e-3), sigma=1.0, size=20_000)  # update latencies around 5 ms
    sketch = LatencySketch()
    for v in values[:1000]:
        sketch.add(float(v))
    size = sketch._counts.nbytes
    for v in values[1000:]:
        sketch.add(float(v))
    assert sketch._counts.nbytes == size and len(sketch.recent) <= 1024 and sketch.count == values.size
    for q in (50, 90, 99, 99.9):
        exact = np.percentile(values, q, method="inverted_cdf")
        assert abs(sketch.quantile_s(q) / exact - 1) <= 0.01, q
    assert sketch.quantile_s(100) == values.max() == sketch.max_s
    assert LatencySketch().quantile_s(99) == 0.0
