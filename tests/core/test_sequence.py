"""The coherent choice between the keys of a sunset sequence (core/search/sequence.py):
the least look variation among each key's candidates within the O margin, exact
(checked against brute force), with what each key gave up."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from cloud_inverse.core.errors import CloudInverseError
from cloud_inverse.core.params import Params, Ranges
from cloud_inverse.core.search import sequence as seq

R = Ranges(sigma_t=(0.0, 10.0), beta=(0.0, 1.0), g=(0.0, 0.9))


def P(sigma_t, beta=0.98, g=0.7, **kw):
    return Params(sigma_t=sigma_t, beta=beta, g=g, **kw)


def test_jump_between_basins_is_avoided():
    # key 2's best is a thin bright cloud, its runner-up (0.01 worse) the dense one the
    # other keys chose: the sequence takes the dense one and says what it gave up
    dense, thin = P(6.0), P(0.5, beta=0.9, g=0.3)
    keys = [[(0.20, dense), (0.25, thin)],
            [(0.18, thin), (0.19, P(5.5))],
            [(0.21, P(6.2)), (0.215, thin)]]
    ch = seq.choose_sequence(keys, R, margin=0.02)
    assert [k.index for k in ch.keys] == [0, 1, 0]
    k1 = ch.keys[1]
    assert k1.best_O == pytest.approx(0.18) and k1.O == pytest.approx(0.19)
    assert k1.given_up == pytest.approx(0.01) and "giving up O 0.0100" in k1.reason
    assert ch.keys[0].reason == "its own best" and ch.keys[0].given_up == 0
    assert ch.variation < ch.independent_variation
    d = ch.to_dict()
    assert d["look"] == ["sigma_t", "beta", "g"] and d["keys"][1]["given_up_O"] == pytest.approx(0.01)


def test_margin_is_respected():
    dense, thin = P(6.0), P(0.5, beta=0.9, g=0.3)
    keys = [[(0.20, dense)], [(0.18, thin), (0.21, P(5.9))], [(0.20, dense)]]
    ch = seq.choose_sequence(keys, R, margin=0.02)     # 0.21 is 0.03 worse: not eligible
    assert ch.keys[1].index == 0 and ch.keys[1].n_eligible == 1
    ch = seq.choose_sequence(keys, R, margin=0.05)
    assert ch.keys[1].index == 1 and ch.keys[1].given_up == pytest.approx(0.03)
    ch = seq.choose_sequence(keys, R, margin=0.0)      # margin 0: each key's own best
    assert [k.index for k in ch.keys] == [0, 0, 0] and ch.variation == ch.independent_variation


def test_matches_brute_force():
    rng = np.random.default_rng(7)
    for trial in range(20):
        keys = []
        for _ in range(int(rng.integers(2, 5))):
            n = int(rng.integers(1, 5))
            keys.append([(float(0.1 + 0.03 * rng.random()),
                          P(float(rng.uniform(0.1, 10)), float(rng.uniform(0.8, 1)), float(rng.uniform(0, 0.9))))
                         for _ in range(n)])
        w = (0.0, 1.0, 30.0)[trial % 3]
        ch = seq.choose_sequence(keys, R, margin=0.02, o_weight=w)
        best = None
        elig = [[i for i, (o, _) in enumerate(c) if i == 0 or o <= c[0][0] + 0.02] for c in keys]
        for combo in itertools.product(*elig):
            v = sum(seq.look_distance(keys[t - 1][combo[t - 1]][1], keys[t][combo[t]][1], R)
                    for t in range(1, len(keys)))
            v += w * sum(max(keys[t][i][0] - keys[t][0][0], 0.0) for t, i in enumerate(combo))
            best = v if best is None else min(best, v)
        got = ch.variation + w * sum(max(k.given_up, 0.0) for k in ch.keys)
        assert got == pytest.approx(best, abs=1e-9), trial
        for k, c in zip(ch.keys, keys):
            assert k.given_up <= 0.02 + 1e-12 and c[k.index][0] == pytest.approx(k.O)
            assert k.best_O == c[0][0] and k.given_up == pytest.approx(k.O - k.best_O)


def test_failed_key_is_skipped_and_neighbours_chained():
    dense, thin = P(6.0), P(0.5, beta=0.9, g=0.3)
    keys = [[(0.20, dense)], None, [(0.18, thin), (0.19, P(6.1))]]
    ch = seq.choose_sequence(keys, R)
    assert ch.keys[1].index is None and "failed" in ch.keys[1].reason
    assert ch.keys[2].index == 1
    assert seq.choose_sequence([None, []], R).keys[0].index is None
    one = seq.choose_sequence([[(0.3, thin), (0.31, dense)]], R)
    assert one.keys[0].index == 0 and one.variation == 0


def test_look_distance_is_log_in_sigma_and_normalised():
    # σ_t 1 → 2 is as far as 4 → 8 (log), and β, g count by their ranges
    assert seq.look_distance(P(1), P(2), R) == pytest.approx(seq.look_distance(P(4), P(8), R))
    assert seq.look_distance(P(1, beta=0.0), P(1, beta=1.0), R) == pytest.approx(1.0)
    assert seq.look_distance(P(1, g=0.0), P(1, g=0.9), R) == pytest.approx(1.0)
    assert seq.look_distance(P(0.0), P(0.1), R) == 0       # both at the σ_t floor (0.1)
    with pytest.raises(CloudInverseError):
        seq.choose_sequence([[(0.1, P(1))]], R, margin=-1)


def test_union_ranges():
    u = seq.union_ranges([Ranges(sigma_t=(0, 4)), Ranges(sigma_t=(0, 8), g=(0.1, 0.8))])
    assert u.sigma_t == (0, 8) and u.g == (0.0, 0.9)


def test_best_is_rank_one_and_a_lower_o_below_it_is_said():
    # Plausible Clouds may rank a cloud-like set first with a slightly higher O: that is
    # the key's best (what a single estimate applies), and taking the lower-O one below
    # it for coherence is reported as such
    dense, thin = P(6.0), P(0.5, beta=0.9, g=0.3)
    keys = [[(0.20, dense)], [(0.19, thin), (0.18, P(5.8, beta=0.6))], [(0.20, dense)]]
    ch = seq.choose_sequence(keys, R)
    k = ch.keys[1]
    assert k.best_O == pytest.approx(0.19) and k.index == 1 and k.given_up == pytest.approx(-0.01)
    assert "took rank 2" in k.reason
    single = seq.choose_sequence([[(0.19, thin), (0.18, dense)]], R)
    assert single.keys[0].index == 0, "one key alone: its rank 1, as a single estimate"


def test_parse_keys():
    from cloud_inverse.commands.estimate_keys import parse_keys
    assert parse_keys(["21:b.jpg", "1:C:/photos/a.jpg"]) == [(1, "C:/photos/a.jpg", None), (21, "b.jpg", None)]
    assert parse_keys([" -5 :x.png"]) == [(-5, "x.png", None)]
    # an explicit sun after a final '@': azimuth, elevation in degrees; other '@'s are the path's
    assert parse_keys(["7:sunset.jpg@250,4.5"]) == [(7, "sunset.jpg", (250.0, 4.5))]
    assert parse_keys(["7:me@home/a.jpg", "8:b@x,y.jpg"]) == [(7, "me@home/a.jpg", None), (8, "b@x,y.jpg", None)]
    for bad, needle in ((["1:a.jpg", "1:b.jpg"], "two keys on frame 1"), (["a.jpg"], "FRAME:PHOTO"),
                        (["x:a.jpg"], "FRAME:PHOTO"), (["3:"], "FRAME:PHOTO"), (["3:@10,20"], "FRAME:PHOTO"),
                        (["3:a.jpg@10,95"], "elevation in")):
        with pytest.raises(CloudInverseError, match=needle):
            parse_keys(bad)


def test_a_small_gain_in_coherence_does_not_spend_the_margin():
    # the best g 0.86 against its neighbours' 0.9: not worth 0.019 of O (O_WEIGHT)
    a, b = P(5.0, beta=1.0, g=0.9), P(5.0, beta=1.0, g=0.86)
    keys = [[(0.45, a)], [(0.64, a)], [(0.90, b), (0.919, a)]]
    assert seq.choose_sequence(keys, R).keys[2].index == 0
    assert seq.choose_sequence(keys, R, o_weight=0.0).keys[2].index == 1
