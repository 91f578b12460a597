"""Upstream's init states (torch pickles of numpy arrays) load with ``weights_only=True`` for every task,
and a pickle that asks for anything but numpy's array reconstruction is refused, not run."""

import pickle

import numpy as np
import pytest

from ravla_libero.embodiment import Libero
from ravla_libero.suites import init_states


def test_every_tasks_init_states_load_without_unpickling_code():
    emb = Libero(Libero.Options(render=False, settle_steps=0, keep_envs=0))
    tasks = emb.libero_tasks()
    assert len(tasks) == 40
    for tid, t in tasks.items():
        states = init_states(t.init_states)
        assert states.ndim == 2 and states.shape[0] >= 50 and states.dtype == np.float64, tid
        assert np.isfinite(states).all(), tid


class Boom:
    def __reduce__(self):
        return (print, ("this must not run",))


def test_an_init_state_file_that_would_run_code_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pruned_init"
    path.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(Exception, match="Weights only load failed|Unsupported global"):
        init_states(path)
    assert "this must not run" not in capsys.readouterr().out
