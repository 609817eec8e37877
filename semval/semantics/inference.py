"""ONNX inference at the image's own resolution: one session per job, any resize strategy.

Per-class scores from every window, flip and scale are blended into one score volume
before the argmax; a network that only gives class ids contributes weighted votes instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from .errors import SegmentationError
from .geometry import STRATEGIES, AxisCover, canvas_size, cover_axis, window_weights
from .model_file import PROJECT_ROOT, locate_model, open_session, verify_model
from .presets import ModelEntry


@dataclass(frozen=True)
class InferenceOptions:
    """How an image is presented to the network (see geometry.canvas_size).

    ``upsample`` is how blended scores reach the output resolution: ``bilinear`` (smooth
    class borders) or ``nearest``. Label maps are always enlarged nearest-neighbour.
    """

    strategy: str = "tile"
    scales: tuple[float, ...] = (1.0,)
    flip: bool = False
    tile_overlap: float = 0.25
    upsample: str = "bilinear"

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise SegmentationError(f"unknown resize strategy {self.strategy!r}; choose one of {list(STRATEGIES)}")
        if not self.scales or min(self.scales) <= 0:
            raise SegmentationError(f"segmentation.scales must be positive numbers, got {list(self.scales)}")
        if not 0.0 <= self.tile_overlap < 1.0:
            raise SegmentationError(f"segmentation.tile_overlap must be in [0, 1), got {self.tile_overlap}")
        if self.upsample not in ("bilinear", "nearest"):
            raise SegmentationError(f"segmentation.upsample must be bilinear or nearest, got {self.upsample!r}")


@dataclass(frozen=True)
class Prediction:
    """Class ids (uint8, image size) and, where the network gives scores, the winning score 0-255."""

    labels: np.ndarray
    confidence: np.ndarray | None


@dataclass(frozen=True)
class NetworkOutput:
    """One image's network output before the argmax and the resize to the image.

    ``scores`` is the (blended) per-class volume, or votes for an ids-only network;
    ``ids`` the graph's own argmax where it was fetched; ``padding`` the (rows, cols)
    cover whose padding is still on both arrays.
    """

    scores: np.ndarray | None
    ids: np.ndarray | None
    image_hw: tuple[int, int]
    passes: int
    padding: tuple[AxisCover, AxisCover] | None = None


def resize(array: np.ndarray, hw: tuple[int, int], interpolation: int) -> np.ndarray:
    """cv2.resize for any channel count; a no-op when the size already matches."""
    if array.shape[:2] == tuple(hw):
        return array
    return cv2.resize(array, (hw[1], hw[0]), interpolation=interpolation)


def resize_image(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    shrinking = hw[0] * hw[1] < image.shape[0] * image.shape[1]
    return resize(image, hw, cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


class OnnxSegmenter:
    """Labels images with one onnxruntime session, checked against its model entry."""

    def __init__(self, entry: ModelEntry, options: InferenceOptions = InferenceOptions(),
                 threads: int = 1, project_root: Path = PROJECT_ROOT):
        self.entry = entry
        self.options = options
        self.model_path = locate_model(entry, project_root)
        verify_model(self.model_path, entry.sha256)
        session_options = ort.SessionOptions()
        session_options.intra_op_num_threads = max(1, threads)
        session_options.inter_op_num_threads = 1
        # Idle workers sleep instead of spinning: the I/O thread and other jobs need the cores.
        session_options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = open_session(self.model_path, session_options, ["CPUExecutionProvider"])
        self._check_declared_shapes()
        self._mean = None if entry.mean is None else np.asarray(entry.mean, np.float32)
        self._std = None if entry.std is None else np.asarray(entry.std, np.float32)

    @property
    def classes(self) -> tuple[str, ...]:
        return self.entry.classes

    @property
    def num_classes(self) -> int:
        return len(self.entry.classes)

    # ---- contract checks -------------------------------------------------------------
    def _expected_shape(self, output: str) -> tuple[int, ...]:
        h, w = self.entry.input_size
        if output == self.entry.ids_output:
            return (1, h, w)
        return (1, h, w, self.num_classes) if self.entry.layout == "NHWC" else (1, self.num_classes, h, w)

    def _shape_error(self, what: str, shape, expected) -> SegmentationError:
        return SegmentationError(
            f"model {self.model_path}: {what} has shape {tuple(shape)} but entry '{self.entry.name}' "
            f"expects {tuple(expected)} (layout {self.entry.layout}, input_size, {self.num_classes} classes); "
            f"fix segmentation.model")

    def _check_declared_shapes(self) -> None:
        """Fail at load time on what the graph declares; dynamic dims are checked per run."""
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if self.entry.input_name not in inputs:
            raise SegmentationError(f"model {self.model_path}: no input named {self.entry.input_name!r} "
                                    f"(inputs: {sorted(inputs)}); fix segmentation.model.input_name")
        h, w = self.entry.input_size
        declared_input = (1, h, w, 3) if self.entry.layout == "NHWC" else (1, 3, h, w)
        self._check_dims(f"input {self.entry.input_name!r}", inputs[self.entry.input_name].shape, declared_input)
        for name in (self.entry.scores_output, self.entry.ids_output):
            if name is None:
                continue
            if name not in outputs:
                raise SegmentationError(f"model {self.model_path}: no output named {name!r} "
                                        f"(outputs: {sorted(outputs)}); fix segmentation.model")
            self._check_dims(f"output {name!r}", outputs[name].shape, self._expected_shape(name))

    def _check_dims(self, what: str, declared, expected) -> None:
        if len(declared) != len(expected) or any(
                isinstance(d, int) and d != e for d, e in zip(declared, expected)):
            raise self._shape_error(what, declared, expected)

    # ---- one network pass --------------------------------------------------------------
    def run_window(self, window_rgb: np.ndarray, with_ids: bool = False) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(scores [H,W,C] as the network gives them, ids [H,W]) for one model-sized RGB window.

        Scores are None for an ids-only network; ids are None unless asked for (or ids-only):
        scores carry everything, so the graph's own argmax is only fetched where it saves work.
        """
        tensor = window_rgb
        if self.entry.dtype == "float32" or self._mean is not None:
            tensor = tensor.astype(np.float32)
            if self._mean is not None:
                tensor = tensor - self._mean
            if self._std is not None:
                tensor = tensor / self._std
        tensor = tensor.astype(self.entry.dtype, copy=False)
        if self.entry.layout == "NCHW":
            tensor = tensor.transpose(2, 0, 1)
        wanted = [self.entry.scores_output] if self.entry.scores_output else []
        if self.entry.ids_output and (with_ids or not wanted):
            wanted.append(self.entry.ids_output)
        results = self.session.run(wanted, {self.entry.input_name: np.ascontiguousarray(tensor[None])})
        outputs = dict(zip(wanted, results))
        for name, result in outputs.items():
            expected = self._expected_shape(name)
            if result.shape != expected:
                raise self._shape_error(f"output {name!r}", result.shape, expected)
        scores = outputs.get(self.entry.scores_output)
        if scores is not None:
            scores = scores[0] if self.entry.layout == "NHWC" else scores[0].transpose(1, 2, 0)
        ids = outputs.get(self.entry.ids_output)
        if ids is not None:
            ids = ids[0]
            if ids.size and (ids.min() < 0 or ids.max() >= self.num_classes):
                raise SegmentationError(
                    f"model {self.model_path}: output gives class id {int(ids.max())} but entry "
                    f"'{self.entry.name}' lists {self.num_classes} classes; fix segmentation.model.classes")
        return scores, ids

    # ---- one image ----------------------------------------------------------------------
    def predict(self, image_rgb: np.ndarray) -> Prediction:
        """Class ids for an RGB uint8 image at its own resolution."""
        return self.finish(self.infer(image_rgb))

    def infer(self, image_rgb: np.ndarray) -> NetworkOutput:
        """The network's part of ``predict``: every pass run and blended, nothing decided yet."""
        image_hw = image_rgb.shape[:2]
        options = self.options
        passes = [(scale, flipped) for scale in options.scales
                  for flipped in ((False, True) if options.flip else (False,))]
        canvases = {s: canvas_size(options.strategy, image_hw, self.entry.input_size, s) for s in options.scales}
        has_scores = self.entry.scores_output is not None
        nearest = not has_scores or options.upsample == "nearest"
        if len(passes) == 1 and nearest:
            return self._infer_nearest(resize_image(image_rgb, canvases[options.scales[0]]), image_hw)

        largest = max(canvases.values(), key=lambda hw: hw[0] * hw[1])
        work_hw = image_hw if image_hw[0] * image_hw[1] <= largest[0] * largest[1] else largest
        total = None
        for scale, flipped in passes:
            canvas_image = resize_image(image_rgb[:, ::-1] if flipped else image_rgb, canvases[scale])
            canvas = resize(self._blend_canvas(canvas_image), work_hw,
                            cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)
            canvas = canvas[:, ::-1] if flipped else canvas
            total = canvas if total is None else np.add(total, canvas, out=total)
        return NetworkOutput(total, None, image_hw, len(passes))

    def finish(self, output: NetworkOutput, with_confidence: bool = True) -> Prediction:
        """Argmax, confidence and the nearest-neighbour resize to the image: no network involved,
        so the stage runs this beside the next image's inference."""
        ids = output.scores.argmax(-1) if output.ids is None else output.ids
        confidence = None
        if self.entry.scores_output is not None and with_confidence:  # blended votes are no confidence
            confidence = winning_score(output.scores, ids)
            if output.passes > 1:
                confidence = confidence / output.passes
        if output.padding is not None:
            rows, cols = output.padding
            ids = _crop(ids, rows, cols)
            confidence = None if confidence is None else _crop(confidence, rows, cols)
        labels = resize(ids.astype(np.uint8), output.image_hw, cv2.INTER_NEAREST)
        if confidence is not None:
            if confidence.dtype != np.uint8:
                confidence = np.clip(np.rint(confidence), 0, 255).astype(np.uint8)
            confidence = resize(confidence, output.image_hw, cv2.INTER_NEAREST)
        return Prediction(labels, confidence)

    def _infer_nearest(self, canvas_image: np.ndarray, image_hw: tuple[int, int]) -> NetworkOutput:
        """One pass, enlarged nearest-neighbour: decided at canvas resolution, no float volume when one window."""
        rows, cols, padded, windows = self._cover(canvas_image)
        if len(windows) == 1:
            scores, ids = self.run_window(padded, with_ids=True)
            return NetworkOutput(scores, ids, image_hw, 1, (rows, cols))
        return NetworkOutput(self._blend_windows(padded, windows), None, image_hw, 1, (rows, cols))

    def _cover(self, canvas_image: np.ndarray):
        """Padding per axis, the padded canvas and the (y, x) starts of its windows."""
        mh, mw = self.entry.input_size
        rows = cover_axis(canvas_image.shape[0], mh, self.options.tile_overlap)
        cols = cover_axis(canvas_image.shape[1], mw, self.options.tile_overlap)
        padded = cv2.copyMakeBorder(canvas_image, rows.pad_before, rows.pad_after, cols.pad_before,
                                    cols.pad_after, cv2.BORDER_CONSTANT, value=(0, 0, 0))
        return rows, cols, padded, [(y, x) for y in rows.starts for x in cols.starts]

    def _blend_canvas(self, canvas_image: np.ndarray) -> np.ndarray:
        """float32 [h,w,C] for a resized image: blended scores, or weighted one-hot votes (ids-only)."""
        rows, cols, padded, windows = self._cover(canvas_image)
        return _crop(self._blend_windows(padded, windows), rows, cols)

    def _blend_windows(self, padded: np.ndarray, windows: list[tuple[int, int]]) -> np.ndarray:
        """Weighted average of the windows' outputs; weights are normalised up front so no division pass."""
        mh, mw = self.entry.input_size
        weights = np.outer(window_weights(mh), window_weights(mw))
        weight_sum = np.zeros(padded.shape[:2], np.float32)
        for y, x in windows:
            weight_sum[y:y + mh, x:x + mw] += weights
        blended = np.zeros(padded.shape[:2] + (self.num_classes,), np.float32)
        weighted = np.empty((mh, mw, self.num_classes), np.float32)
        for y, x in windows:
            scores, ids = self.run_window(padded[y:y + mh, x:x + mw])
            share = weights / weight_sum[y:y + mh, x:x + mw]
            target = blended[y:y + mh, x:x + mw]
            if scores is not None:
                np.multiply(scores, share[..., None], out=weighted)
                target += weighted
            else:
                votes = ids[..., None].astype(np.intp)
                np.put_along_axis(target, votes, np.take_along_axis(target, votes, -1) + share[..., None], -1)
        return blended

def winning_score(scores: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """scores[..., ids] per pixel.

    On a contiguous volume one flat gather is about 3x faster than np.take_along_axis
    (0.7 against 2.2 ms on a 513x513x19 volume), and it runs for every image.
    """
    if not scores.flags.c_contiguous:
        return np.take_along_axis(scores, ids[..., None], -1)[..., 0]
    channels = scores.shape[-1]
    offsets = np.arange(0, ids.size * channels, channels, dtype=np.intp).reshape(ids.shape)
    return scores.reshape(-1)[offsets + ids]


def _crop(array: np.ndarray, rows: AxisCover, cols: AxisCover) -> np.ndarray:
    """Drop the padding again."""
    return array[rows.pad_before:array.shape[0] - rows.pad_after, cols.pad_before:array.shape[1] - cols.pad_after]
