"""Worker processes: they share the cores instead of each taking all of them."""

import pytest
import torch

from torchrl_pcjepa.workers import process_pool, usable_cores


def _threads(_):
    return torch.get_num_threads()


@pytest.mark.heavy
def test_workers_run_torch_on_the_threads_they_are_given():
    with process_pool(2, threads=1) as pool:
        assert list(pool.map(_threads, range(2))) == [1, 1]
    with pytest.raises(ValueError, match="threads"):
        process_pool(2, threads=0)
    assert usable_cores() >= 1


@pytest.mark.heavy
def test_an_evaluation_over_workers_gives_each_its_share_of_the_cores(reacher_ds, monkeypatch):
    import torchrl_pcjepa.evaluate as ev

    asked = []

    def pool(workers, threads):
        asked.append((workers, threads))
        raise RuntimeError("no pool needed")

    monkeypatch.setattr(ev, "process_pool", pool)
    monkeypatch.setattr(ev, "usable_cores", lambda: 8)
    cfg = ev.EvalConfig(policy="random", seeds=(1,), episodes=2)
    for workers, threads, expected in ((4, None, 2), (3, None, 2), (16, None, 1), (2, 3, 3)):
        with pytest.raises(RuntimeError, match="no pool"):
            ev.evaluate(reacher_ds.folder, cfg, workers=workers, progress=False, threads=threads)
        assert asked[-1] == (workers, expected)
