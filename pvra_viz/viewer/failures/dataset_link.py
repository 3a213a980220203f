"""From a row of the Failures view to the Dataset view: open the evaluation's dataset there, load
the row's method (from the spec report.json gives) when the app has not loaded it, and show the
sample with it."""

from __future__ import annotations

from pvra_viz.triage import Row
from pvra_viz.viewer.evaluation_folder import evaluation_dataset, same_dataset


def open_in_dataset_view(panel, row: Row) -> None:
    """Switch this tab to the Dataset view on the row's sample, with the row's method shown.

    The dataset is the one report.json names when the Dataset view has another one open.
    Predictions: the Dataset view's ``show_method(name)`` hook (issue 10 part 2) when it exists.
    """
    dataset_panel = panel.session.panels.get("Dataset")
    if dataset_panel is None:
        return
    wanted = evaluation_dataset(panel.info)
    open_ds = dataset_panel.dataset
    if wanted and (open_ds is None or not same_dataset(open_ds, wanted)):
        dataset_panel.path.value = wanted
        dataset_panel.opened_once = True  # it is opened here, not again on activation
        if not dataset_panel.open(wanted):
            return
    elif open_ds is None:
        dataset_panel.opened_once = True
        if not dataset_panel.open(dataset_panel.path.value):
            return
    show_method(panel, dataset_panel, row.method)
    dataset_panel.go_to_id(row.sample_id)
    if panel.session.view.value != "Dataset":
        panel.session.view.value = "Dataset"


def method_spec(info: dict, name: str) -> str | None:
    """The --pred spec report.json gives for a method (what evaluate resolved), if any."""
    for m in info.get("methods", []) or []:
        if isinstance(m, dict) and m.get("name") == name and isinstance(m.get("spec"), str) and m["spec"]:
            return m["spec"]
    return None


def show_method(panel, dataset_panel, name: str) -> None:
    """Make the row's method the one the Dataset view shows: the Dataset view's own
    ``show_method`` hook if it has one; else load it into the app's methods (from its spec in
    report.json) when it is not loaded yet, and choose it in the vote inspector."""
    hook = getattr(dataset_panel, "show_method", None)
    if callable(hook):
        hook(name)
        return
    registry = getattr(panel.app, "methods", None)
    if registry is None or not hasattr(registry, "get"):
        return
    if registry.get(name) is None:
        spec = method_spec(panel.info, name)
        if spec is None:
            panel.session.notify("Predictions not shown", f"method {name!r} is not loaded in the app and "
                                 "report.json does not say how to load it", error=True)
            return
        dataset = dataset_panel.dataset
        kit = getattr(dataset, "kit", None)
        try:
            try:
                registry.load("predictions", spec, dataset=dataset, kit=kit)
            except TypeError:  # a registry whose load() takes no dataset
                registry.load("predictions", spec, kit=kit)
        except Exception as e:  # MethodLoadError and the loaders' own errors name the file
            panel.session.notify("Cannot load method", f"{name} ({spec}): {e}", error=True)
            return
    predictions = getattr(dataset_panel, "predictions", None)
    inspect = getattr(predictions, "inspect", None)
    if inspect is not None and name in list(inspect.options):
        inspect.value = name
