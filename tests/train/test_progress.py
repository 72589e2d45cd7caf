"""The training progress bar shows the time budget when training is time-limited (not a step
total that would read as hours), and steps otherwise."""
import time

from train.train import TrainingProgress


def test_time_limited_bar_counts_seconds_of_the_budget(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    bar = TrainingProgress("cpu", total_steps=10500, start_step=0, time_limit_s=1800)
    assert bar.bar.total == 1800 and bar.bar.unit == "s"
    clock[0] += 42.4
    bar.loss = 1.5
    bar.update(7)
    assert bar.bar.n == 42 and "step=7" in bar.bar.postfix and "loss=1.500" in bar.bar.postfix
    clock[0] += 5000  # past the budget: the bar stops at its total
    bar.update(9)
    assert bar.bar.n == 1800
    bar.close()


def test_step_bar_without_a_time_limit():
    bar = TrainingProgress("cpu", total_steps=100, start_step=10, time_limit_s=0)
    assert bar.bar.total == 100 and bar.bar.n == 10
    bar.update(17)
    assert bar.bar.n == 17
    bar.close()
