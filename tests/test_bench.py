"""The speed benchmarks run end to end and report ratios against their peers (no timing asserts)."""
import io

from avatarbench.benchmarks import metrics_speed, neural_speed


def _run_quick(bench, peers: tuple[str, ...]) -> str:
    """The quick benchmark's output, after checking that each peer's row ends in a positive ratio."""
    out = io.StringIO()
    assert bench.main(repeats=1, quick=True, out=out) == 0
    text = out.getvalue()
    for peer in peers:
        ratio = next(line for line in text.splitlines() if peer in line).split()[-1]
        assert ratio.endswith("x") and float(ratio[:-1]) > 0
    return text


def test_quick_benchmark_reports_every_peer():
    text = _run_quick(metrics_speed, ("trimesh closest_point", "trimesh contains", "scipy nearest vertex"))
    for protocol in ("occnet-v1", "metaavatar-cape-v1", "lvd-v1"):
        assert protocol in text


def test_quick_neural_benchmark_reports_every_peer():
    text = _run_quick(neural_speed, ("denormals kept", "every sample", "libigl"))
    fine, dense = (int(n.replace(",", "")) for n in text.rsplit("coarse-to-fine ", 1)[1].split(", every sample "))
    assert fine < dense == 65 ** 3
