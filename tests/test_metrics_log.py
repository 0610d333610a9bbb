"""The plain progress line (no terminal): its ETA follows the recent rate."""

from catsac_jax import metrics_log


def test_plain_eta_uses_the_recent_rate_not_the_whole_run(capsys):
    now = [0.0]
    bar = metrics_log.Progress(total=20_000, initial=0, enabled=True, clock=lambda: now[0])
    for chunk in range(1, 11):  # 5 random-phase chunks of 0.1 s, then 5 learning ones of 10 s
        now[0] += 0.1 if chunk <= 5 else 10.0
        bar.update(chunk * 1000, 1000, 100.0, 1.0)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    # 10K steps left at the last 5 chunks' 10 s per 1000 (the whole run's average: 50 s)
    assert last.startswith("step 10000/20000") and last.endswith("ETA 0:01:40")
    assert bar.eta_seconds() == 100.0


def test_eta_before_a_full_window_uses_every_chunk_since_the_start():
    now = [100.0]
    bar = metrics_log.Progress(total=5000, initial=2000, enabled=False, clock=lambda: now[0])
    now[0] += 4.0
    bar.update(3000, 1000, 250.0, 0.0)  # a resume at 2000: 1000 steps in 4 s, 2000 left
    assert bar.eta_seconds() == 8.0
