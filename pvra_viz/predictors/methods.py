"""``--pred NAME[=VALUE]``: from what a user types to a :class:`Method` that ``evaluate``, the
viewer and ``pvra-viz predict`` all use the same way.

Grammar:

- ``NAME=FILE.csv``: a BOP results CSV (:mod:`pvra_viz.predictors.bop_csv`).
- ``NAME=FILE`` (any other file): prediction records (:mod:`pvra_viz.predictors.records`).
- ``NAME=CKPT.pth`` (``.pt``, ``.ckpt``): a PVRA checkpoint (:func:`_checkpoint_method`).
- ``NAME=package.module:factory``: a plugin Predictor (:func:`_plugin_method`).
- ``NAME`` alone: a built-in method: ``gt`` (the ground-truth oracle), ``pvra`` (the demo
  checkpoint), ``icp-gt`` / ``icp-<method>`` (CAD-ICP-PCA on ground-truth masks or another
  method's roles: the ``--pred <method>=VALUE`` on the same command line, else the built-in
  ``<method>``; ``icp-<method>=VALUE`` names the mask method's file itself), ``refine-<method>``
  (CAD refinement of another method's poses on its roles, :mod:`pvra_viz.predictors.refine`;
  the same rules for its source method as ``icp-``). A built-in that
  this install does not have yet is a clear error, never a fallback to something else.

NAME labels the method's column in reports and its rows in samples.csv: letters, digits, ``.``,
``_``, ``-``. A :class:`~pvra_viz.predictors.method_types.Method` is a :class:`~pvra_viz.predictors.Predictor` too (``name``,
``predict``). ``prediction(sample)`` never raises: a sample that a file has no record of is the
failure "no prediction", a predictor that raises is a failure with its reason. For worker
processes (``evaluate --jobs``) a Method is rebuilt from its ``spec`` string
(:func:`resolve_method` in the worker), never pickled.
"""

from __future__ import annotations

import re
from pathlib import Path

from pvra_viz.io import UnsafePathError, check_name
from pvra_viz.predictors import Prediction, Predictor, failed
from pvra_viz.predictors.method_types import Method, MethodError, MethodNotAvailable, PluginsRefused, PredictorMethod

CHECKPOINT_SUFFIXES = (".pth", ".pt", ".ckpt", ".pth.tar")  # PVN3D writes <name>.pth.tar
_PLUGIN_RE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_]\w*$")
BUILTINS = ("gt", "pvra", "icp-gt", "icp-<method>", "refine-<method>")
# Methods derived from another method's prediction: PREFIX + the source method's name.
DERIVED_PREFIXES = ("icp-", "refine-")


class RecordsMethod(Method):
    """Predictions read from a records file (checked against the dataset when one is given)."""

    kind = "records"

    def __init__(self, name: str, path: str | Path, dataset=None, spec: str | None = None):
        from pvra_viz.predictors.records import RecordError, RecordFile

        super().__init__(name, spec, str(path))
        try:
            self.file = RecordFile(path)
        except RecordError as e:
            raise MethodError(str(e)) from None
        if dataset is not None:
            for sample_id in self.file.ids:
                try:
                    dataset.locate(sample_id)
                except KeyError:
                    raise MethodError(f"{path}: line {self.file.line_of(sample_id)}: a record for sample "
                                      f"{sample_id!r}, which is not in the dataset {dataset.location}") from None

    def _predict(self, sample) -> Prediction:
        if sample.id not in self.file:
            return failed(sample, self.name, f"no prediction ({Path(self.source).name} has no record of this sample)")
        p = self.file.get(sample.id)
        if p.pixel is not None and len(p.pixel) and (p.pixel.min() < 0 or p.pixel.max() >= sample.width * sample.height):
            return failed(sample, self.name, f"{self.source}: line {self.file.line_of(sample.id)}: pixel indices "
                                             f"outside the {sample.width}x{sample.height} image")
        return p

    def close(self) -> None:
        self.file.close()


class BopCsvMethod(Method):
    """Poses from a BOP results CSV: target row -> T_cam_target, base row -> T_cam_base and the
    assembled pose from the kit; no roles."""

    kind = "bop_csv"

    def __init__(self, name: str, path: str | Path, dataset=None, spec: str | None = None):
        from pvra_viz.predictors import bop_csv

        super().__init__(name, spec, str(path))
        try:
            rows = bop_csv.read_bop_csv(path)
            if dataset is not None:
                bop_csv.check_rows(path, rows, dataset)
        except bop_csv.BopCsvError as e:
            raise MethodError(str(e)) from None
        self._rows = bop_csv.rows_by_image(rows)

    def _predict(self, sample) -> Prediction:
        from pvra_viz.predictors.bop_csv import prediction_from_rows

        key = (sample.step, _number_of(sample.id))
        rows = self._rows.get(key)
        if not rows:
            # The same words for every such sample, so the report counts them as one reason.
            return failed(sample, self.name, f"no prediction ({Path(self.source).name} has no row for this image)")
        return prediction_from_rows(rows, sample.id, sample.step, sample.kit, self.name, Path(self.source).name)


def _number_of(sample_id: str) -> int:
    """The sample's number in its file names: the last part of its id (both layouts)."""
    return int(str(sample_id).rsplit("/", 1)[-1])


# ---------------------------------------------------------------------------------------------
# Resolution


def parse_spec(spec: str) -> tuple[str, str | None]:
    """(NAME, VALUE or None) of ``NAME[=VALUE]``; MethodError for an empty or unsafe name."""
    text = str(spec).strip()
    name, sep, value = text.partition("=")
    name, value = name.strip(), value.strip()
    if not name:
        raise MethodError(f"--pred {spec!r}: expected NAME=FILE or a built-in name ({', '.join(BUILTINS)})")
    try:
        check_name(name, "method name")
    except UnsafePathError as e:
        raise MethodError(f"--pred {spec!r}: {e}") from None
    if sep and not value:
        raise MethodError(f"--pred {spec!r}: nothing after '=' (expected NAME=FILE)")
    return name, (value if sep else None)


def resolve_method(spec: str, dataset=None, *, kit=None, allow_plugins: bool = False) -> Method:
    """The Method a ``--pred`` spec names (see the module docstring for the grammar).

    ``dataset``: when given, prediction files are checked against it (every record and row must be
    one of its samples, every obj_id one of its kit's parts) and built-ins may use its kit; ``kit``
    is used where no dataset is given. ``allow_plugins``: a ``package.module:factory`` imports and
    runs code, so it is refused (PluginsRefused) unless the caller is a command line the user
    typed; text from a browser or a report.json never passes True.
    Raises MethodError naming the spec, file and line.
    """
    name, value = parse_spec(spec)
    kit = kit if kit is not None else getattr(dataset, "kit", None)
    derived = _derived_method(name, spec, dataset, kit, value)  # icp-X[=VALUE], refine-X[=VALUE]
    if derived is not None:
        return derived
    if value is None:
        return _builtin_method(name, spec, dataset, kit)
    path = Path(value).expanduser()
    if path.suffix.lower() == ".csv":
        return BopCsvMethod(name, path, dataset, spec=spec)
    if path.name.lower().endswith(CHECKPOINT_SUFFIXES):
        return _checkpoint_method(name, path, dataset, kit, spec)
    if _PLUGIN_RE.match(value) and not path.exists():
        if not allow_plugins:
            raise PluginsRefused(f"--pred {spec!r}: {value} names code to import (a plugin), which is "
                                 "loaded only from the command line: pvra-viz app --model package.module:factory, "
                                 "or --pred NAME=package.module:factory of evaluate / predict")
        return _plugin_method(name, value, dataset, kit, spec)
    if path.is_dir():
        raise MethodError(f"--pred {spec!r}: {path} is a folder; expected a prediction records file (.jsonl) "
                          "or a BOP results CSV (.csv)")
    return RecordsMethod(name, path, dataset, spec=spec)


def resolve_methods(specs: list[str], dataset=None, *, kit=None, allow_plugins: bool = False) -> list[Method]:
    """Every spec resolved; MethodError for two methods of one name. ``icp-X`` takes the masks
    of the ``--pred X=VALUE`` given beside it, ``refine-X`` its poses and roles.
    ``allow_plugins``: see :func:`resolve_method`."""
    methods: list[Method] = []
    for spec in link_derived_specs(list(specs)):
        m = resolve_method(spec, dataset, kit=kit, allow_plugins=allow_plugins)
        if any(other.name == m.name for other in methods):
            raise MethodError(f"--pred {spec!r}: a second method named {m.name!r} (each --pred needs its own NAME)")
        methods.append(m)
    return methods


def link_derived_specs(specs: list[str]) -> list[str]:
    """``icp-X`` or ``refine-X`` (no value) next to ``--pred X=VALUE`` on the same command line
    becomes ``icp-X=VALUE`` (``refine-X=VALUE``): that very method, in a spec that a worker
    process can resolve on its own. Other specs are returned unchanged."""
    given = {}
    for spec in specs:
        name, sep, value = str(spec).strip().partition("=")
        if sep and value.strip():
            given.setdefault(name.strip(), value.strip())
    out = []
    for spec in specs:
        name, sep, _ = str(spec).strip().partition("=")
        name = name.strip()
        prefix = next((p for p in DERIVED_PREFIXES if name.startswith(p)), "")
        source = name[len(prefix):]
        if not sep and prefix and source and source != "gt" and source in given:
            out.append(f"{name}={given[source]}")
        else:
            out.append(spec)
    return out


def method_from_predictor(predictor: Predictor, name: str | None = None) -> Method:
    """Wrap a Predictor object made in code (no spec: it cannot be rebuilt in a worker process)."""
    if isinstance(predictor, Method):
        return predictor
    return PredictorMethod(name or predictor.name, predictor)


def _builtin_method(name: str, spec: str, dataset, kit) -> Method:
    if name == "gt":
        from pvra_viz.predictors.oracle import GroundTruthPredictor

        return PredictorMethod("gt", GroundTruthPredictor("gt"), spec=spec, kind="builtin",
                               source="the dataset's ground truth")
    if name == "pvra":
        return _demo_checkpoint_method(name, dataset, kit, spec)
    if Path(name).suffix or Path(name).exists():
        raise MethodError(f"--pred {spec!r}: a file needs a name for its column: NAME=FILE, e.g. "
                          f"mine={name}")
    raise MethodError(f"--pred {spec!r}: unknown method {name!r}: built-in methods are {', '.join(BUILTINS)}; "
                      "a file is given as NAME=FILE (.csv: BOP results; other: prediction records)")


# ---------------------------------------------------------------------------------------------
# Dispatch points of methods that other parts of the project provide. Each raises a clear
# MethodError until its owner fills it in; none falls back to another method.


def _checkpoint_method(name: str, path: Path, dataset, kit, spec: str) -> Method:
    """``NAME=ckpt.pth.tar``: a PVRA checkpoint (:class:`pvra_viz.predictors.pvra.PvraPredictor`),
    loaded with ``weights_only=True``; refused when it was trained on another kit."""
    from pvra_viz.models.checkpoint import CheckpointError
    from pvra_viz.predictors.pvra import PvraPredictor

    try:
        predictor = PvraPredictor(path, name=name)
        if kit is not None:
            predictor.check_kit(kit)
    except CheckpointError as e:
        raise MethodError(f"--pred {spec!r}: {e}") from None
    return PredictorMethod(name, predictor, spec=spec, kind="checkpoint", source=str(path))


def _demo_checkpoint_method(name: str, dataset, kit, spec: str) -> Method:
    """The name ``pvra`` alone: the demo checkpoint shipped with the package."""
    from pvra_viz.predictors.pvra import demo_checkpoint_path

    path = demo_checkpoint_path()
    if not path.is_file():
        raise MethodNotAvailable(f"--pred {spec!r}: the demo checkpoint {path} is missing from this install")
    return _checkpoint_method(name, path, dataset, kit, spec)


def _plugin_method(name: str, target: str, dataset, kit, spec: str) -> Method:
    """``NAME=package.module:factory``: ``factory()`` must return a Predictor (an object with
    ``name`` and ``predict(sample) -> Prediction``). Importing runs the user's code: it is a
    module the user names, like a Python import."""
    import importlib

    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # ImportError, or the plugin's own error at import
        raise MethodError(f"--pred {spec!r}: cannot import {module_name!r}: {type(e).__name__}: {e}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise MethodError(f"--pred {spec!r}: {module_name!r} has no callable {attr!r}")
    try:
        predictor = factory()
    except Exception as e:
        raise MethodError(f"--pred {spec!r}: {target}() failed: {type(e).__name__}: {e}") from None
    if not isinstance(predictor, Predictor):
        raise MethodError(f"--pred {spec!r}: {target}() returned {type(predictor).__name__}, which is not a "
                          "Predictor (it needs a 'name' and a 'predict(sample)' method)")
    return PredictorMethod(name, predictor, spec=spec, kind="plugin", source=target)




def _derived_method(name: str, spec: str, dataset, kit, value: str | None) -> Method | None:
    """``icp-X[=VALUE]`` (CAD-ICP-PCA on the roles of the method ``X[=VALUE]``; ``icp-gt``: on the
    ground-truth masks) and ``refine-X[=VALUE]`` (the poses of ``X[=VALUE]`` refined against the
    CAD models on its roles); None for any other name."""
    if name.startswith("icp-") and len(name) > 4:
        from pvra_viz.predictors.icp_pca import GT_MASKS, icp_method

        if name[4:] == GT_MASKS:
            if value is not None:
                raise MethodError(f"--pred {spec!r}: icp-gt registers the dataset's own masks and takes no file "
                                  "(write --pred icp-gt)")
            return icp_method(name, spec, GT_MASKS)
        return icp_method(name, spec, _source_method(spec, "its masks come from", name[4:], value, dataset, kit))
    if name.startswith("refine-") and len(name) > 7:
        from pvra_viz.predictors.refine import refine_method

        return refine_method(name, spec, _source_method(spec, "it refines the poses of", name[7:], value, dataset,
                                                         kit))
    return None


def _source_method(spec: str, uses: str, source: str, value: str | None, dataset, kit) -> Method:
    """The method ``source[=value]`` that a derived method builds on, resolved like any other;
    a MethodError naming the derived spec (``uses`` says what it takes from it) where it cannot be."""
    source_spec = source if value is None else f"{source}={value}"
    try:
        return resolve_method(source_spec, dataset, kit=kit)
    except MethodError as e:
        raise MethodError(f"--pred {spec!r}: {uses} the method {source_spec!r}, which cannot be used: {e}") from None
