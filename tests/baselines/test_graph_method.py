"""vpr.baselines.graph_method: the graph model's rows embed the frame's labels or the segmenter's."""

from __future__ import annotations

import numpy as np
import pytest

from vpr.baselines.graph_method import GraphMethod


class _LabelsOf:
    """A stand-in segmenter that returns the labels of a frame it was shown (or all road)."""

    def __init__(self, frames):
        self.labels = {f.rgb.tobytes(): f.labels for f in frames}
        self.calls = 0

    def segment(self, rgb, depth=None):
        self.calls += 1
        return self.labels.get(rgb.tobytes(), np.full(rgb.shape[:2], 3, np.uint8))


def test_the_predicted_labels_row_embeds_the_segmenters_labels(tiny_world):
    from vpr.runtime import default_model_path
    from vpr.runtime.readers import open_dataset

    frames = list(open_dataset(tiny_world).select(conditions=["night"], cameras=["forward"]))[:3]
    truth = GraphMethod(default_model_path())
    perfect = GraphMethod(default_model_path(), _LabelsOf(frames))
    assert truth.name == "ours (ground-truth labels)" and perfect.name == "ours (predicted labels)"
    np.testing.assert_allclose(perfect.describe(frames), truth.describe(frames), atol=1e-6)
    assert perfect.segmenter.calls == 3
    road = GraphMethod(default_model_path(), _LabelsOf([]))
    assert not np.allclose(road.describe(frames[:1]), truth.describe(frames[:1]), atol=1e-3)
    with pytest.raises(ValueError, match="segment"):
        GraphMethod(default_model_path(), object())
