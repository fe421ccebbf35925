import math

from groundstation.evaluation.bench_tls import measure, report


def test_both_links_are_timed_in_one_run():
    t = measure(n=8, blocks=2)
    assert len(t.round_trip_ms["none"]) == len(t.round_trip_ms["mtls"]) == 8
    assert all(0.0 < ms < 2000.0 for v in t.round_trip_ms.values() for ms in v)
    assert math.isfinite(t.ratio) and t.ratio > 0
    assert "mTLS / TCP" in report(t)
