"""The benchmark runner: a local process pool and the serial runner give the same results."""

import torch

from learner.bench.runner import LocalPool, Serial


def _work(x: int) -> tuple[int, int]:
    if x == 3:
        raise ValueError("three is bad")
    g = torch.Generator().manual_seed(x)
    return torch.get_num_threads(), int(torch.randint(0, 10**6, (1,), generator=g))


def test_local_pool_and_serial_agree_and_report_failures_by_key():
    tasks = [(("task", x), _work, (x,)) for x in range(5)]
    serial = dict(Serial().run(tasks))
    pooled = dict(LocalPool(workers=2, threads=1).run(tasks))
    assert set(serial) == set(pooled) == {("task", x) for x in range(5)}
    for key in serial:
        if key == ("task", 3):
            assert isinstance(serial[key], ValueError) and isinstance(pooled[key], ValueError)
            assert "three is bad" in str(pooled[key])
        else:
            assert serial[key] == pooled[key]
            assert pooled[key][0] == 1  # one torch thread per worker process
