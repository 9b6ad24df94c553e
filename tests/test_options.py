"""PredictorOptions (issue 52, point 2): one typed value for how a model is opened, checked when it
is made, taken by Predictor.from_path as the keyword arguments of earlier releases were."""

from __future__ import annotations

import numpy as np
import pytest

from stereorisk.errors import StereoRiskError
from stereorisk.runtime.options import PredictorOptions
from stereorisk.runtime.predict import Predictor


def test_head_options_copies_and_fields() -> None:
    opts = PredictorOptions(device="cpu", threads=1, head="huber", beta=4.0, risk=True)
    assert (opts.device, opts.threads, opts.risk) == ("cpu", 1, True)
    assert opts.head_options() == {"head": "huber", "beta": 4.0}  # only what was given
    assert opts.with_(threads=2).threads == 2 and opts.threads == 1  # frozen: a copy
    assert set(opts.as_dict()) == {f for f in PredictorOptions.__dataclass_fields__}


@pytest.mark.parametrize(("changes", "message"), [
    ({"interval": 1.5}, "`interval` must be a level in"),
    ({"quantile": 0.0}, "`quantile` must be a level in"),
    ({"precision": "fp8"}, "`precision` must be one of"),
])
def test_options_are_checked_when_made(changes, message) -> None:
    with pytest.raises(StereoRiskError, match=message):
        PredictorOptions(**changes)
    with pytest.raises(StereoRiskError, match=message):  # and when changed
        PredictorOptions().with_(**changes)


def test_from_path_with_options_equals_the_keyword_form() -> None:
    rng = np.random.default_rng(1)
    left = rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    typed = Predictor.from_path(None, PredictorOptions(risk=True, threads=1))
    keywords = Predictor.from_path(risk=True, threads=1)
    for a, b in zip(typed.predict(left, right), keywords.predict(left, right)):
        np.testing.assert_array_equal(a, b)
    assert typed.risk and typed.info["model"] == keywords.info["model"]
    with pytest.raises(StereoRiskError, match="no risk map"):
        Predictor.from_path("sgbm", PredictorOptions(risk=True))
    with pytest.raises(StereoRiskError, match="search range"):
        Predictor.from_path(None, PredictorOptions(max_disp=64.0))
