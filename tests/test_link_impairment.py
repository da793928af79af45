"""One direction of a bad link (bridge.link_impairment): delay and jitter as `mlcs sim`'s radio
uses them, and the loss, bursts, duplication and outages of `mlcs sitl --link-*` and
`mlcs relay`. Pure: the line is stepped by hand."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.link_impairment import ImpairedLine, Impairment, parse_outage

DT = 0.005
N = 20000


def _delay(latency: float, jitter: float, seed: int) -> ImpairedLine:
    return ImpairedLine(Impairment(delay_s=latency, jitter_s=jitter), DT, seed=seed)


def _through(line: ImpairedLine, n: int = N, per_step: int = 1) -> list[int]:
    """Send 0..n-1 (per_step a step) and collect what arrives, in arrival order."""
    got = []
    for k in range(n):
        line.send(k, k // per_step)
        got += [it for _, _, it in line.arrived(k // per_step)]
    return got + [it for _, _, it in line.arrived(10 ** 9)]


def _loss_runs(got: list[int], n: int) -> np.ndarray:
    """Lengths of the runs of consecutive items lost."""
    lost = np.ones(n, dtype=bool)
    lost[got] = False
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_a_delay_line_delivers_late_in_order_and_seeded():
    line: ImpairedLine[int] = _delay(0.05, 0.0, seed=1)
    for k in range(20):
        line.send(k, k)
    assert line.arrived(9) == [] and line.arrived(10) == [(10, 0, 0)]  # 50 ms = 10 steps
    jittery: ImpairedLine[int] = _delay(0.05, 0.02, seed=1)
    for k in range(2000):
        jittery.send(k, k)
    got = [(jittery_step, sent) for jittery_step in range(2100) for _, sent, _ in jittery.arrived(jittery_step)]
    delays = np.array([step - sent for step, sent in got]) * DT
    assert sorted(s for _, s in got) == list(range(2000))                # every message arrives once
    assert delays.min() >= 0.03 - 1e-9 and delays.max() <= 0.07 + 1e-9   # latency ± 20 ms
    assert delays.mean() == pytest.approx(0.05, abs=0.002) and delays.std() == pytest.approx(0.04 / 12 ** 0.5, rel=0.1)
    assert any(a[1] > b[1] for a, b in zip(got, got[1:]))                # a message may overtake another
    again: ImpairedLine[int] = _delay(0.05, 0.02, seed=1)
    for k in range(2000):
        again.send(k, k)
    assert [(st, s) for st in range(2100) for _, s, _ in again.arrived(st)] == got


def test_messages_sent_together_arrive_in_send_order_and_are_never_compared():
    """Two MAVLink messages sent in one step with one delay (a ground station's burst) once made
    the heap compare the messages themselves and killed the vehicle process."""
    class Unordered:
        pass
    line: ImpairedLine[Unordered] = _delay(0.05, 0.01, seed=3)
    sent = [Unordered() for _ in range(200)]
    for k, item in enumerate(sent):
        line.send(item, k // 10)                                         # ten per step
    got = [item for step in range(40) for _, _, item in line.arrived(step)]
    assert len(got) == 200 and set(map(id, got)) == set(map(id, sent))
    fixed: ImpairedLine[Unordered] = _delay(0.05, 0.0, seed=3)
    for item in sent[:10]:
        fixed.send(item, 0)
    assert [it for _, _, it in fixed.arrived(10)] == sent[:10]


def test_independent_loss_has_its_rate_and_no_bursts():
    line: ImpairedLine[int] = ImpairedLine(Impairment(loss=0.3), DT, seed=7)
    got = _through(line)
    assert line.lost == N - len(got) and line.sent == N
    assert line.lost / N == pytest.approx(0.3, abs=3 * (0.3 * 0.7 / N) ** 0.5)
    assert _loss_runs(got, N).mean() == pytest.approx(1 / 0.7, rel=0.05)     # geometric runs
    assert got == sorted(got)                                                  # no delay: in order


def test_bursty_loss_keeps_the_rate_and_makes_runs_of_its_mean_length():
    line: ImpairedLine[int] = ImpairedLine(Impairment(loss=0.2, burst=5.0), DT, seed=7)
    got = _through(line, 4 * N)
    rate = 1 - len(got) / (4 * N)
    assert rate == pytest.approx(0.2, abs=0.02)
    assert _loss_runs(got, 4 * N).mean() == pytest.approx(5.0, rel=0.1)


def test_duplicates_and_outages():
    line: ImpairedLine[int] = ImpairedLine(Impairment(duplicate=0.1, outages=((1.0, 0.5),)), DT, seed=2)
    got = _through(line, 1000)
    lost = set(range(1000)) - set(got)
    assert lost == set(range(200, 300))                  # sent from 1.0 s for 0.5 s, 5 ms a step
    assert line.lost_in_outage == 100 and line.lost == 0
    assert len(got) - len(set(got)) == line.duplicated and 50 < line.duplicated < 130
    assert "lost in outages 100" in line.summary() and f"duplicated {line.duplicated}" in line.summary()


def test_adding_loss_keeps_the_delays_of_what_gets_through():
    """Delays, loss and duplication draw from their own seeded streams: the n-th item through a
    lossy line gets the delay the n-th item of the loss-free line got."""
    clean, lossy = _delay(0.05, 0.02, seed=4), ImpairedLine(Impairment(loss=0.5, delay_s=0.05, jitter_s=0.02), DT, 4)
    for k in range(400):
        clean.send(k, k)
        lossy.send(k, k)
    delays = lambda line: [a - sent for a, sent, _ in sorted(line.arrived(10 ** 6), key=lambda e: e[1])]  # noqa: E731
    through = delays(lossy)
    assert 100 < len(through) < 300 and len(set(through)) > 3
    assert through == delays(clean)[:len(through)]
    again = ImpairedLine(Impairment(loss=0.5, delay_s=0.05, jitter_s=0.02), DT, 4)
    for k in range(400):
        again.send(k, k)
    assert delays(again) == through                                             # and it is seeded


@pytest.mark.parametrize("kwargs, message", [
    (dict(loss=1.0), "loss must be in [0, 1)"),
    (dict(loss=-0.1), "loss must be in [0, 1)"),
    (dict(loss=0.9, burst=2.0), "impossible"),
    (dict(burst=0.5), "burst"),
    (dict(delay_s=-1.0), "delay and jitter"),
    (dict(jitter_s=float("nan")), "jitter_s must be finite"),
    (dict(duplicate=2.0), "duplicate"),
    (dict(outages=((5.0, 0.0),)), "outage"),
])
def test_impossible_impairments_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace(")", r"\)")):
        Impairment(**kwargs)


def test_outage_text():
    assert parse_outage("30:2") == (30.0, 2.0)
    with pytest.raises(ValueError, match="START_S:DURATION_S"):
        parse_outage("30")
    assert Impairment().none and not Impairment(loss=0.1).none
    assert ImpairedLine(Impairment(), DT, 1).immediate
