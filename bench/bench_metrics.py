"""Benchmark of the metrics: one JSON line per figure.

    .venv/bin/python bench/bench_metrics.py [--repeats N] [--samples 1724]

Figures (goals from issue 8; a benchmark, not a timed test):
- mssd_continuous_10k_nema17: MSSD of one pose on the real Nema17 motor mesh subdivided to 10k
  vertices, continuous symmetry about its axis: ours (exact: hull vertices + certified branch and
  bound) against a 315-step discretisation like bop_toolkit's (every vertex, one pass per
  symmetry) in the same run. Goal: at least 10x faster, and never above it
  (``max_excess_mm`` over the poses: ours - discretised, <= 0).
- mssd_continuous_10k_cylinder: the same on a 10k-vertex cylinder, where every vertex is on the
  convex hull: the envelope algorithm alone, without the hull's help.
- mssd_continuous_10k_nema17_all_vertices: ours on every vertex (no hull), for the split of the gain.
- mssd_real_part: ours per call on the real (not subdivided) Nema17 parts, mean over the parts.
- evaluation_1724x2: scoring 1,724 samples x 2 poses (target and assembled, MSSD each with the
  continuous symmetry) on the real Nema17 kit, plus Table 2 per method and per step and samples.csv;
  synthetic poses (ground truth perturbed at random), no disk I/O (reading samples is the
  datasets benchmark's figure). Goal: <= 10 s on this 2-core machine.
- evaluate_demo_gt_per_sample: ``evaluate(demo dataset, ["gt"])``, samples read from disk
  (640x480), per sample: what a real run costs, I/O included.
- bootstrap_1724x3 (issue 17): the 95 % bootstrap intervals of every Table 2 figure (overall and
  per step) of 3 methods x 1,724 samples, and their 3 paired comparisons, from cold (no cached
  resamples). Goal: <= 2 s.
- decomposition_overhead_scoring: score_sample with the pose-error split and the what-if errors
  against without them (ratio), on evaluation_1724x2's synthetic poses: what they cost the metrics.
- decomposition_overhead_evaluate: ``evaluate(demo dataset, [a BOP CSV of perturbed gt poses])``
  with against without them (ratio): the cheapest method there is, so the largest share they can
  take of a real run. Goal: <= 1.10.
- records_write_1724 / records_read_1724: a prediction-records file of 1,724 samples with
  12,288 labelled points each (pixel, role, role_prob, keypoints): write it, then open it and read
  every record with its arrays.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import emit, median_ms  # noqa: E402
from pvra_viz import geometry  # noqa: E402
from pvra_viz.kits.spec import ContinuousSymmetry, Part, load_spec  # noqa: E402
from pvra_viz.metrics.mssd import make_geometry, mssd_discretised_m, mssd_m  # noqa: E402

NEMA17_DIR = Path(__file__).resolve().parents[2] / "shared" / "cad" / "nema17"
if not (NEMA17_DIR / "Nema17.ply").is_file():
    NEMA17_DIR = Path("/work/shared/cad/nema17")


def _nema17_spec(mesh_dir: Path) -> dict:
    """The paper's Nema17 kit (continuous z symmetry for every part), as tests/conftest.py has it."""
    order = ["Nema17", "sun_gear", "housing", "carrier", "cover"]
    t_mm = {"sun_gear": (0, 0, 58.5), "housing": (0, 0, 50.5), "carrier": (0, 0, 77.5), "cover": (0, 0, 84.5)}
    return {"name": "nema17_reducer", "units": "m",
            "parts": [{"name": n, "mesh": str(mesh_dir / f"{n}.ply"), "obj_id": i + 1,
                       "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]} for i, n in enumerate(order)],
            "order": order, "assembled": {n: {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": list(t)} for n, t in t_mm.items()},
            "base": {"sun_gear": "Nema17", "housing": "Nema17", "carrier": "housing", "cover": "housing"}}


def _poses(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T_gt = geometry.make_T(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                               [0, 0, 0.4] + rng.normal(size=3) * 0.05)
        noise = geometry.make_T(Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix(), rng.normal(size=3) * 0.005)
        out.append((T_gt @ noise, T_gt))
    return out


def _to_10k(mesh):
    """The mesh with faces subdivided (midpoints) until it has 10,000 vertices or just over."""
    mesh = mesh.subdivide()
    lo, hi = 0, len(mesh.faces)
    while lo < hi:  # fewest faces of a second subdivision that reach 10k vertices
        mid = (lo + hi) // 2
        if len(mesh.subdivide(face_index=np.arange(mid)).vertices) >= 10_000:
            hi = mid
        else:
            lo = mid + 1
    return mesh.subdivide(face_index=np.arange(lo))


def bench_mssd_10k(name: str, mesh, repeats: int) -> None:
    axis = ContinuousSymmetry(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    part = Part(name, mesh, symmetries_continuous=[axis])
    geom = make_geometry(mesh.vertices, [], [axis])
    geom_all = make_geometry(mesh.vertices, [], [axis], use_hull=False)
    poses = _poses(20, seed=1)
    excess = max((mssd_m(geom, Te, Tg) - mssd_discretised_m(part, Te, Tg)) * 1000 for Te, Tg in poses)
    gap = float(np.mean([(mssd_discretised_m(part, Te, Tg) - mssd_m(geom, Te, Tg)) * 1000 for Te, Tg in poses]))
    state = {"i": 0}

    def runner(fn):
        def run():
            Te, Tg = poses[state["i"] % len(poses)]
            state["i"] += 1
            fn(Te, Tg)
        return run

    ours = median_ms(runner(lambda Te, Tg: mssd_m(geom, Te, Tg)), repeats * 10)
    ref = median_ms(runner(lambda Te, Tg: mssd_discretised_m(part, Te, Tg)), repeats)
    emit(f"mssd_continuous_10k_{name}", ours, "ms", ref="315-step discretisation, every vertex (bop_toolkit's mssd)",
         ref_value=round(ref, 3), ratio=round(ours / ref, 4), vertices=len(mesh.vertices), hull_vertices=len(geom.points),
         max_excess_mm=float(f"{excess:.3g}"), mean_gap_mm=round(gap, 6), goal="ratio <= 0.1, max_excess_mm <= 0")
    if len(geom.points) < len(mesh.vertices):
        all_v = median_ms(runner(lambda Te, Tg: mssd_m(geom_all, Te, Tg)), repeats * 2)
        emit(f"mssd_continuous_10k_{name}_all_vertices", all_v, "ms", ref_value=round(ref, 3), ratio=round(all_v / ref, 4),
             vertices=len(mesh.vertices), note="ours without the convex hull")


def bench_real_parts(kit, repeats: int) -> None:
    poses = _poses(50, seed=2)
    times = []
    for part in kit.parts.values():
        mssd_m(part, *poses[0])  # the hull, once per part
        i = iter(range(10 ** 9))
        times.append(median_ms(lambda: mssd_m(part, *poses[next(i) % len(poses)]), repeats * 20))
    emit("mssd_real_part", float(np.mean(times)), "ms", parts=len(times), note="mean over the Nema17 parts, continuous z")


def bench_evaluation(kit, n_samples: int) -> None:
    from pvra_viz.datasets.sample import Sample
    from pvra_viz.metrics.errors import score_sample
    from pvra_viz.metrics.evaluate import EvaluationResult, MethodInfo
    from pvra_viz.metrics.report import samples_csv_text
    from pvra_viz.metrics.tables import table_rows
    from pvra_viz.predictors import Prediction

    rng = np.random.default_rng(3)
    tiny = dict(rgb=np.zeros((1, 1, 3), np.uint8), depth_m=np.zeros((1, 1), np.float32), K=np.eye(3),
                labels=np.zeros((1, 1), np.uint8), source="synthetic")
    samples, predictions = [], []
    poses = _poses(n_samples, seed=4)
    for n in range(n_samples):
        step = 1 + n % kit.n_steps
        st = kit.step(step)
        T_base = poses[n][1]
        T_target = T_base @ geometry.make_T(np.eye(3), [0.1, 0.0, 0.0])
        s = Sample(id=f"stage_{step}/{n}", step=step, index=n, kit=kit,
                   T_cam_part={st.base: T_base, st.target: T_target}, **tiny)
        noise = lambda: geometry.rotation_about_axis(rng.normal(size=3), rng.normal() * 0.1) @ geometry.make_T(np.eye(3), rng.normal(size=3) * 0.003)  # noqa: E731
        T_base_est = T_base @ noise()
        predictions.append(Prediction(sample_id=s.id, method="m", T_cam_target=T_target @ noise(),
                                      T_cam_assembled=T_base_est @ kit.T_base_target(st.target), T_cam_base=T_base_est))
        samples.append(s)
    for part in kit.parts.values():  # hulls, as the first sample of each part would in a run
        mssd_m(part, *poses[0])
    t0 = time.perf_counter()
    scores = [score_sample(s, p) for s, p in zip(samples, predictions)]
    t_score = time.perf_counter() - t0
    result = EvaluationResult(dataset="synthetic", layout="6dapose", split=None, kit=kit.name, steps=list(range(1, kit.n_steps + 1)),
                              limit=None, methods=[MethodInfo("m")], scores=scores, n_samples=n_samples)
    table_rows(result.overall())
    for summaries in result.per_step().values():
        table_rows(summaries)
    samples_csv_text(scores)
    total = time.perf_counter() - t0
    emit("evaluation_1724x2", total, "s", samples=n_samples, poses=2 * n_samples, scoring_s=round(t_score, 3),
         per_pose_ms=round(t_score / (2 * n_samples) * 1000, 4), goal="<= 10 s",
         note="synthetic poses on the real Nema17 kit (continuous symmetries), no disk I/O; Table 2 overall and per step, samples.csv text")


def bench_demo_gt() -> None:
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.metrics.evaluate import evaluate

    root = demo_dataset_path(progress=False)
    evaluate(root, ["gt"], limit=2)  # warm-up: imports, first reads
    r = evaluate(root, ["gt"])
    emit("evaluate_demo_gt_per_sample", r.elapsed_s / r.n_done * 1000, "ms", samples=r.n_done,
         note="640x480 samples read from disk, the gt oracle, scoring; jobs=1")


def _synthetic_scores(n: int, methods: int = 3) -> dict[str, list]:
    from pvra_viz.metrics.errors import SampleScore

    rng = np.random.default_rng(9)
    out = {}
    for k in range(methods):
        scores = []
        for i in range(n):
            e_t, e_a = (None, None) if rng.random() < 0.04 else (float(rng.gamma(2, 0.04)), float(rng.gamma(2, 0.05)))
            scores.append(SampleScore(f"stage_{1 + i % 4}/{i}", f"m{k}", 1 + i % 4, "t", "b", e_target=e_t, e_assembly=e_a,
                                      e_step=None if e_t is None else (e_t + e_a) / 2, ssa=float(rng.random())))
        out[f"m{k}"] = scores
    return out


def bench_bootstrap(n: int = 1724) -> None:
    from pvra_viz.metrics.intervals import N_RESAMPLES, pairwise_comparisons, resample_counts, summary_intervals

    by_method = _synthetic_scores(n)
    resample_counts.cache_clear()
    t0 = time.perf_counter()
    for scores in by_method.values():
        summary_intervals(scores)
        for t in range(1, 5):
            summary_intervals([s for s in scores if s.step == t])
    pairwise_comparisons(by_method)
    total = time.perf_counter() - t0
    emit("bootstrap_1724x3", total, "s", samples=n, methods=3, resamples=N_RESAMPLES, goal="<= 2 s",
         note="ci95 of every Table 2 figure overall and per step (4 steps), 3 paired comparisons; cold")


def bench_decomposition_scoring(kit, n: int) -> None:
    from pvra_viz.metrics.errors import score_sample
    from pvra_viz.predictors import Prediction
    from pvra_viz.datasets.sample import Sample

    rng = np.random.default_rng(3)
    tiny = dict(rgb=np.zeros((1, 1, 3), np.uint8), depth_m=np.zeros((1, 1), np.float32), K=np.eye(3),
                labels=np.zeros((1, 1), np.uint8), source="synthetic")
    pairs = []
    for i, (T_est, T_base) in enumerate(_poses(n, seed=4)):
        step = 1 + i % kit.n_steps
        st = kit.step(step)
        T_target = T_base @ geometry.make_T(np.eye(3), [0.1, 0.0, 0.0])
        s = Sample(id=f"stage_{step}/{i}", step=step, index=i, kit=kit, T_cam_part={st.base: T_base, st.target: T_target}, **tiny)
        noise = geometry.rotation_about_axis(rng.normal(size=3), rng.normal() * 0.1) @ geometry.make_T(np.eye(3), rng.normal(size=3) * 0.003)
        pairs.append((s, Prediction(sample_id=s.id, method="m", T_cam_target=T_target @ noise,
                                    T_cam_assembled=T_base @ noise @ kit.T_base_target(st.target))))
    for s, p in pairs[:10]:  # hulls and part frames, as the first samples of a run
        score_sample(s, p)
    times = {}
    for decompose in (False, True):
        t0 = time.perf_counter()
        for s, p in pairs:
            score_sample(s, p, decompose=decompose)
        times[decompose] = time.perf_counter() - t0
    emit("decomposition_overhead_scoring", times[True] / times[False], "x", samples=n, with_s=round(times[True], 3),
         without_s=round(times[False], 3), note="score_sample with / without the error split and what-if (6 more MSSDs "
         "at most per sample; the twist's is skipped under a continuous symmetry)")


def bench_decomposition_evaluate(limit: int | None = None) -> None:
    import functools

    from pvra_viz.datasets import open_dataset
    from pvra_viz.datasets.demo_data import demo_dataset_path
    from pvra_viz.metrics import evaluate as evaluate_module
    from pvra_viz.metrics.errors import score_sample
    from pvra_viz.predictors import Prediction
    from pvra_viz.predictors.bop_csv import write_bop_csv

    ds = open_dataset(demo_dataset_path(progress=False))
    rng = np.random.default_rng(6)
    preds = []
    for step, index in ds.keys():
        smp = ds.sample(step, index)
        noise = geometry.rotation_about_axis(rng.normal(size=3), rng.normal() * 0.1) @ geometry.make_T(np.eye(3), rng.normal(size=3) * 0.003)
        T_base = smp.T_cam_part[smp.base] @ noise
        preds.append(Prediction(smp.id, "pert", smp.T_cam_part[smp.target] @ noise, T_base @ smp.kit.T_base_target(smp.target),
                                T_cam_base=T_base))
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = write_bop_csv(Path(tmp) / "pert.csv", preds, ds)
        spec = f"pert={csv_path}"
        evaluate_module.evaluate(ds, [spec], limit=2)  # warm-up
        times = {}
        original = evaluate_module.score_sample
        try:
            for decompose in (False, True, False, True):  # twice each, interleaved: drift shows
                evaluate_module.score_sample = functools.partial(original, decompose=decompose)
                r = evaluate_module.evaluate(ds, [spec], limit=limit)
                times.setdefault(decompose, []).append(r.elapsed_s)
        finally:
            evaluate_module.score_sample = original
    with_s, without_s = min(times[True]), min(times[False])
    emit("decomposition_overhead_evaluate", with_s / without_s, "x", samples=r.n_done, with_s=round(with_s, 3),
         without_s=round(without_s, 3), goal="<= 1.10",
         note="evaluate(demo dataset, BOP CSV of perturbed gt poses), jobs=1, best of 2 each; samples read from disk")


def bench_records(n: int = 1724) -> None:
    from pvra_viz.predictors import Prediction
    from pvra_viz.predictors.records import RecordFile, write_records

    rng = np.random.default_rng(5)
    preds = [Prediction(sample_id=f"stage_1/{i}", method="m", T_cam_target=np.eye(4), T_cam_assembled=np.eye(4),
                        pixel=np.sort(rng.choice(640 * 480, 12288, replace=False)),
                        role=rng.integers(0, 3, 12288).astype(np.uint8), role_prob=rng.random((12288, 3)).astype(np.float32),
                        keypoints_target_cam=rng.random((8, 3)).astype(np.float32),
                        keypoints_assembled_cam=rng.random((8, 3)).astype(np.float32), time_s=0.1) for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "preds.jsonl"
        t0 = time.perf_counter()
        write_records(path, preds)
        t_write = time.perf_counter() - t0
        size_mb = (path.stat().st_size + path.with_suffix(".npz").stat().st_size) / 1e6
        t0 = time.perf_counter()
        f = RecordFile(path)
        for sid in f.ids:
            f.get(sid)
        f.close()
        t_read = time.perf_counter() - t0
    emit("records_write_1724", t_write, "s", samples=n, points=12288, size_mb=round(size_mb, 1))
    emit("records_read_1724", t_read, "s", samples=n, note="open (every line checked) + every record with its arrays")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=1724)
    ap.add_argument("--only", default=None, metavar="NAMES",
                    help="comma-separated groups to run: mssd, evaluation, records, demo, bootstrap, decomposition "
                         "(default all)")
    ap.add_argument("--limit", type=int, default=None, help="samples of the demo dataset for decomposition_overhead_evaluate")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    run = lambda group: only is None or group in only  # noqa: E731
    import trimesh

    if not (NEMA17_DIR / "Nema17.ply").is_file():
        print(json.dumps({"skipped": f"real Nema17 meshes not found at {NEMA17_DIR}"}))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        spec = Path(tmp) / "kit.json"
        spec.write_text(json.dumps(_nema17_spec(NEMA17_DIR)))
        kit = load_spec(spec)
    if run("mssd"):
        motor = trimesh.load(NEMA17_DIR / "Nema17.ply", force="mesh")
        bench_mssd_10k("nema17", _to_10k(motor), args.repeats)
        bench_mssd_10k("cylinder", trimesh.creation.cylinder(radius=0.02, height=0.03, sections=5000), args.repeats)
        bench_real_parts(kit, args.repeats)
    if run("evaluation"):
        bench_evaluation(kit, args.samples)
    if run("records"):
        bench_records(args.samples)
    if run("demo"):
        bench_demo_gt()
    if run("bootstrap"):
        bench_bootstrap(args.samples)
    if run("decomposition"):
        bench_decomposition_scoring(kit, args.samples)
        bench_decomposition_evaluate(args.limit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
