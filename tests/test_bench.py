"""The speed benchmark runs end to end and reports ratios against its peers (no timing asserts)."""
import io

from avatarbench.benchmarks import metrics_speed


def test_quick_benchmark_reports_every_peer():
    out = io.StringIO()
    assert metrics_speed.main(repeats=1, quick=True, out=out) == 0
    text = out.getvalue()
    for peer in ("trimesh closest_point", "trimesh contains", "scipy nearest vertex"):
        line = next(line for line in text.splitlines() if peer in line)
        ratio = line.split()[-1]
        assert ratio.endswith("x") and float(ratio[:-1]) > 0
    for protocol in ("occnet-v1", "metaavatar-cape-v1", "lvd-v1"):
        assert protocol in text


def test_quick_neural_benchmark_reports_every_peer():
    from avatarbench.benchmarks import neural_speed

    out = io.StringIO()
    assert neural_speed.main(repeats=1, quick=True, out=out) == 0
    text = out.getvalue()
    for peer in ("denormals kept", "every sample", "libigl"):
        line = next(line for line in text.splitlines() if peer in line)
        ratio = line.split()[-1]
        assert ratio.endswith("x") and float(ratio[:-1]) > 0
    fine, dense = (int(n.replace(",", "")) for n in text.rsplit("coarse-to-fine ", 1)[1].split(", every sample "))
    assert fine < dense == 65 ** 3
