"""What a method is, for everything that runs one: :class:`Method` and its kinds that wrap code
(:class:`PredictorMethod`, :class:`DerivedMethod`), and :class:`MethodError`.

The registry (:mod:`pvra_viz.predictors.methods`) turns ``--pred`` text into these; the methods
it builds from other modules (CAD-ICP-PCA, ``refine-X``) make them too. Both import this module
and it imports neither, so the registry can import the methods without a circle.

A Method's predictions are in the sample's optical camera frame, metres (see
:class:`~pvra_viz.predictors.Prediction`).
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path

from pvra_viz.predictors import Prediction, Predictor, failed


class MethodError(ValueError):
    """A ``--pred`` spec that cannot be resolved; the message names the spec (and file, line)."""


class PluginsRefused(MethodError):
    """A ``package.module:factory`` spec where the caller did not allow importing code."""


class MethodNotAvailable(MethodError):
    """A method that this install of pvra-viz does not provide yet."""


class Method:
    """A named method: ``prediction(sample) -> Prediction``, never raising.

    ``spec``: the ``--pred`` text it was resolved from (what a worker process resolves again);
    ``kind``: 'builtin', 'records', 'bop_csv', 'checkpoint', 'plugin' or 'predictor';
    ``source``: the file or object behind it, for messages and reports.
    """

    kind = "predictor"

    def __init__(self, name: str, spec: str | None = None, source: str = ""):
        self.name = name
        self.spec = spec
        self.source = source

    def prediction(self, sample) -> Prediction:
        try:
            p = self._predict(sample)
            if not isinstance(p, Prediction):
                return failed(sample, self.name, f"the method returned {type(p).__name__}, not a Prediction")
        except Exception as e:  # a method's bug or bad input is that sample's failure, not a crash
            last = traceback.extract_tb(e.__traceback__)[-1:]
            where = f" ({Path(last[0].filename).name}:{last[0].lineno})" if last else ""
            return failed(sample, self.name, f"{type(e).__name__}: {e}{where}")
        p.method = self.name
        return p

    def predict(self, sample) -> Prediction:  # the Predictor protocol
        return self.prediction(sample)

    def predictions(self, samples: list) -> list[Prediction]:
        """The predictions of several samples, never raising (a method that batches runs them at once)."""
        return [self.prediction(s) for s in samples]

    def _predict(self, sample) -> Prediction:
        raise NotImplementedError

    def close(self) -> None:
        """Release files (records' .npz)."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} {self.kind} {self.source}>"


class PredictorMethod(Method):
    """Any Predictor (the oracle, a checkpoint, a plugin) as a Method; fills ``time_s`` with the
    wall time of ``predict`` when the predictor does not."""

    def __init__(self, name: str, predictor: Predictor, spec: str | None = None, kind: str = "predictor",
                 source: str = ""):
        super().__init__(name, spec, source or type(predictor).__name__)
        self.predictor = predictor
        self.kind = kind

    def _predict(self, sample) -> Prediction:
        t0 = time.perf_counter()
        p = self.predictor.predict(sample)
        if isinstance(p, Prediction) and p.time_s is None:
            p.time_s = time.perf_counter() - t0
        return p

    def predictions(self, samples: list) -> list[Prediction]:
        batch = getattr(self.predictor, "predict_batch", None)
        if batch is None or len(samples) < 2:
            return super().predictions(samples)
        try:
            out = batch(samples)
            if len(out) != len(samples) or not all(isinstance(p, Prediction) for p in out):
                raise TypeError("predict_batch did not return one Prediction per sample")
        except Exception:  # whatever broke the batch, each sample on its own says which one it was
            return super().predictions(samples)
        for p in out:
            p.method = self.name
        return out


class DerivedMethod(Method):
    """A method computed from another Method's prediction of the same sample (``icp-X``,
    ``refine-X``): ``derive(sample, source_prediction) -> Prediction``. It runs the source per
    sample; ``prediction_with_masks`` takes the source's Prediction where the caller already has
    it (``evaluate`` runs X once for X and its derived methods: see ``masks_from``)."""

    kind = "builtin"

    def __init__(self, name: str, spec: str, source: str, source_method: Method, derive, predictor=None):
        super().__init__(name, spec, source)
        self.masks = source_method        # the method whose prediction (roles, poses) this one uses
        self.masks_from = source_method.name
        self.derive = derive
        self.predictor = predictor

    def _predict(self, sample) -> Prediction:
        return self.derive(sample, self.masks.prediction(sample))

    def predictions(self, samples: list) -> list[Prediction]:
        return [self.prediction_with_masks(s, p) for s, p in zip(samples, self.masks.predictions(samples))]

    def prediction_with_masks(self, sample, source_prediction: Prediction) -> Prediction:
        try:
            p = self.derive(sample, source_prediction)
        except Exception as e:  # derive does not raise for a bad prediction; belt and braces for a caller's loop
            return failed(sample, self.name, f"{type(e).__name__}: {e}")
        p.method = self.name
        return p

    def close(self) -> None:
        self.masks.close()
