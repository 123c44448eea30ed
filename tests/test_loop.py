"""The smoothing loop (_smoothing.loop): runs in threads keep their own callbacks and times."""

import threading
import time

import numpy as np
import pytest
from helpers import ball

import dmtjax


@pytest.mark.parametrize("backend", ["host", "xla"])
def test_concurrent_runs_keep_their_callbacks(backend, monkeypatch):
    from dmtjax._smoothing import cpu as _host
    if backend == "xla":  # the compiled loop (on the CPU, relax takes the host pass)
        monkeypatch.setattr(_host, "eligible", lambda *a: False)
    mesh = dmtjax.extract_volume(ball(6)[0], t_in=0.0)
    # Two starts of the same shapes (one compiled loop) whose records differ.
    starts = [mesh, mesh.with_positions(dmtjax.relax(mesh, 3, record=()).mesh.positions)]
    dmtjax.relax(starts[0], 60, record_every=10, record=("energy",))  # compiled before
    barrier = threading.Barrier(2)
    seen, results = ([], []), [None, None]

    def one(i):
        def callback(step, values):
            seen[i].append((step, values["energy"], values["time"]))
            time.sleep(0.005)  # the other run's records come in meanwhile

        barrier.wait()
        results[i] = dmtjax.relax(starts[i], 60, record_every=10, record=("energy",),
                                  callback=callback)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results[0].history["energy"][0] != results[1].history["energy"][0]
    for got, res in zip(seen, results):
        h = res.history
        assert [k for k, _, _ in got] == list(range(0, 61, 10)) == h["step"].tolist()
        np.testing.assert_allclose([e for _, e, _ in got], h["energy"], rtol=1e-12)
        np.testing.assert_array_equal(np.float32([t for _, _, t in got]), h["time"])
        assert np.all(np.diff(h["time"]) > 0)  # its own clock: the sleeps are in it
