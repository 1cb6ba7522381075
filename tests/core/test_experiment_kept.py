"""The render-back experiment keeps its Cycles renders by key (commands/experiment/photos._kept):
a rerun reuses them, and a render made again is said, with what changed."""
import numpy as np

from cloud_inverse.commands.experiment.photos import _kept


def test_a_kept_render_is_reused_and_a_changed_one_is_said(tmp_path, capsys):
    path = tmp_path / "photo_layer.npz"
    calls = []

    def make(v):
        calls.append(v)
        return np.full(3, v), 12.0

    first = _kept(path, {"samples": 256, "seed": 1}, lambda: make(1.0))
    again = _kept(path, {"samples": 256, "seed": 1}, lambda: make(2.0))
    assert calls == [1.0] and again[-1] == 0.0 and np.array_equal(again[0], first[0])
    assert capsys.readouterr().err == ""
    other = _kept(path, {"samples": 1024, "seed": 1}, lambda: make(3.0))
    assert calls == [1.0, 3.0] and other[-1] == 12.0 and np.all(other[0] == 3.0)
    err = capsys.readouterr().err
    assert "samples: 256 → 1024" in err and "making it again" in err and "seed" not in err
