"""Snap: a part's pose fitted to the observed depth from where the user (or a propagation, or a
label under check) put it.

1. Coarse: the observed points near the model at the given pose (within ``near_m`` + ``near_d``
   x d of its surface) go through refine-X's refinement
   (:class:`pvra_viz.predictors.refine.CadRefiner`: starts over the part's symmetry period, the
   best by CAD-ICP-PCA's fit score, then robust point-to-plane ICP) from 9 starts: the drop, the
   drop shifted by half its reach along each camera axis, and by its whole reach along the
   part's own axis; and from ``template_starts`` more, where the model's depth rendered at the
   drop and shifted over the image matches the observed depth best (:func:`depth_template_starts`:
   a small part dropped most of its size away is found there, not by ICP).
2. Fine: of the coarse fits within the bound (and the template matches as found), the
   ``finalists`` that the rendered model fits the depth best
   (:mod:`pvra_viz.annotation.quality`'s ``cost_mm``) are refined on the points within
   ``refine_near`` x d, and the best by that cost is kept. The fit score counts every point near
   the model, whoever's it is; the rendering sees where the depth goes past the model.
3. Along the axis, then polish: the pose slides along the part's axis (parts stacked on one another
   share an outline there) and then moves in halving steps, to the lowest depth cost.
4. On the table: a part that ends nearly flat on the frame's table plane and within a few mm of
   it is set down on it (:func:`set_down`) and slid and turned within the plane, where the depth
   fits that no worse than its noise: along the motor's sides, under the housing of the same
   outline, the depth cannot tell 4 mm up from resting, nor a 2-degree tilt; the table can.

The choice among the finalists, the slide along the axis and the final verdict put a small price
on the distance from the given pose (``move_cost``), so that between poses the depth fits alike
the nearer one wins (the ranking of the coarse fits and the polish's steps compare the depth's
cost alone, within the bound). A snap is kept only when it fits the
depth better than the given pose. It never moves the part's axis farther than ``max_move`` x d or
``max_move_m``, whichever is larger, and the result's text states the bound: a larger jump is more
likely a wrong basin than a correction, and an annotator must see it rather than have it happen.
A pose the depth does not contradict and sees on only a few pixels is left alone.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field, replace

import numpy as np

from pvra_viz.datasets.sample import backproject
from pvra_viz.geometry import perpendicular
from pvra_viz.predictors.refine import CadRefiner, RefineSettings, axis_move_m

SNAP_REFINE = RefineSettings(min_gain=0.0, max_move=10.0)  # the snap applies its own bound below


@dataclass(frozen=True)
class SnapSettings:
    near_m: float = 0.02        # first pass: observed points within this of the model (a drop is within ~2 cm)
    near_d: float = 0.3         # ... plus this x d
    refine_near: float = 0.08   # second pass, after the first fit: within this x d
    max_move: float = 0.5       # x d: the farthest a kept snap moves the part's axis ...
    max_move_m: float = 0.03    # ... or this, the larger: a drop 2 cm and 20 degrees off a small part
    finalists: int = 3          # coarse fits given the fine pass, the one the depth fits best kept
    axial_step_mm: float = 3.0  # the slide along the part's axis, tried in these steps up to the bound
    polish_mm: float = 2.0      # the last steps on the depth's cost, from this ...
    polish_min_mm: float = 0.25  # ... halving down to this (0 polish_mm: none)
    polish_fine_mm: float = 1.0  # steps larger than this judged on the search's grid, the rest on every pixel
    move_cost: float = 0.02     # mm of depth cost per mm moved: between poses the depth fits alike, the nearer
    min_seen_px: int = 50       # a pose the depth does not contradict, seen on fewer pixels, is left alone
    table_distance_m: float = 0.004  # points this close to the frame's table plane are the table's
    agreement_drop: float = 0.02  # a snap after which the depth agrees with less of the part is refused
    placed_m: float = 0.004  # observed points this close to a part already placed are that part's
    search_width_px: int = 320  # the search's depth cost renders on a grid of about this many pixels across
    template_starts: int = 3    # starts from matching the model's rendered depth across the image near the drop
    rest_gap_mm: float = 12.0   # a part whose lowest point ends within this of the table plane ...
    rest_tilt_deg: float = 6.0  # ... with a face of its hull within this of flat is set down on the table ...
    rest_tolerance_mm: float = 0.25  # ... where the depth's cost rises no more than this (its noise)
    refine: RefineSettings = field(default_factory=lambda: SNAP_REFINE)


@dataclass
class SnapResult:
    T_cam_part: np.ndarray      # the snapped pose, or the given one where the snap was not kept
    kept: bool
    move_m: float               # how far the snap moved the part's axis (refine's axis_move_m)
    points: int                 # observed points it fitted
    score_before: float | None
    score_after: float | None
    note: str                   # what happened, in words (with the bound when it refused)
    quality_given: object = None  # the given pose's DepthAgreement (where the snap got as far as comparing)
    quality_snapped: object = None  # the snapped pose's


class Snapper:
    """Snaps part poses of samples (one model cache per part; thread-safe to share once built)."""

    def __init__(self, settings: SnapSettings | None = None) -> None:
        self.settings = settings or SnapSettings()
        self.refiner = CadRefiner(self.settings.refine)
        self._per_image: dict[tuple, tuple] = {}  # (what, id(depth image)) -> (weakref to it, its table plane / distances)
        self._lock = threading.Lock()
        self._casters: dict[str, tuple] = {}  # part name -> (the Part, its ModelCaster)
        self._hulls: dict[str, tuple] = {}  # part name -> (the Part, its convex hull's facet normals and vertices)

    def agreement(self, sample, part_name: str, T_cam_part: np.ndarray) -> float | None:
        """The share of the part's pixels whose depth agrees with the pose (quality.py)."""
        return self.quality(sample, part_name, T_cam_part).agreement

    def quality(self, sample, part_name: str, T_cam_part: np.ndarray):
        """The pose's :class:`~pvra_viz.annotation.quality.DepthAgreement` with the sample's depth."""
        from pvra_viz.annotation.quality import depth_agreement

        return depth_agreement(self._caster(sample, part_name), T_cam_part, sample.K, sample.depth_m,
                               dist_observed_mm=self._per_depth(sample, "distance", _distance_mm))

    def cost(self, sample, part_name: str, T_cam_part: np.ndarray, coarse: bool = False) -> float:
        """The pose's depth cost (quality's ``cost_mm``, inf where no pixel decides), computed lean:
        the search compares about a hundred poses and needs this number alone. ``coarse``: on a
        grid of about ``search_width_px`` pixels across whatever the image's size (ranking fits
        and sliding along the axis cost what they cost at 320x240; the polish and snap()'s
        verdicts see every pixel: at 640x480 the coarse polish recovered 84.5 % of the drops
        against 88 %)."""
        from pvra_viz.annotation.quality import depth_cost_mm

        dist = self._per_depth(sample, "distance", _distance_mm)
        stride = max(1, int(round(dist.shape[1] / self.settings.search_width_px))) if coarse else 1
        c = depth_cost_mm(self._caster(sample, part_name), T_cam_part, sample.K, dist, stride=stride)
        return np.inf if c is None else c

    def _caster(self, sample, part_name: str):
        from pvra_viz.datasets.gt_info import ModelCaster

        caster = self._casters.get(part_name)
        part = sample.kit.parts[part_name]
        if caster is None or caster[0] is not part:
            caster = self._casters[part_name] = (part, ModelCaster.of_mesh(part.mesh))
        return caster[1]

    def table_plane(self, sample) -> np.ndarray | None:
        """The frame's table plane (n, d; n . p + d = 0), found once per depth image: its points
        are not the part's, and a part resting on the table would be pulled into it."""
        return self._per_depth(sample, "table", lambda s: _table_plane(s, self.settings.table_distance_m))

    def _per_depth(self, sample, what: str, make):
        """``make(sample)``, computed once per depth image (kept while that image lives)."""
        depth = sample.depth_m
        key = (what, id(depth))
        with self._lock:
            hit = self._per_image.get(key)
            if hit is not None and hit[0]() is depth:
                return hit[1]
        value = make(sample)
        with self._lock:
            if len(self._per_image) > 32:
                self._per_image.clear()
            self._per_image[key] = (weakref.ref(depth), value)
        return value

    def observed_near(self, sample, part_name: str, T_cam_part: np.ndarray, radius_m: float,
                      placed: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """(N, 3) camera-frame points of the depth within ``radius_m`` of the model at the pose,
        the table's points left out, and those within ``placed_m`` of a part in ``placed`` (other
        parts' poses already known: their points are theirs)."""
        model = self.refiner.icp.model(sample.kit.parts[part_name])
        depth, K = np.asarray(sample.depth_m), np.asarray(sample.K, float)
        h, w = depth.shape
        R, t = T_cam_part[:3, :3], T_cam_part[:3, 3]
        centre_part = (model.points.min(0) + model.points.max(0)) / 2
        centre = R @ centre_part + t
        reach = model.diameter_m / 2 + radius_m
        if centre[2] - reach <= 1e-3:
            v, u = np.nonzero(depth > 0)  # the part reaches the camera plane: look everywhere
        else:  # the pixels of the sphere around the part
            r_px = max(K[0, 0], K[1, 1]) * reach / (centre[2] - reach)
            cu, cv = K[0, 0] * centre[0] / centre[2] + K[0, 2], K[1, 1] * centre[1] / centre[2] + K[1, 2]
            u0, u1 = int(max(0, np.floor(cu - r_px))), int(min(w, np.ceil(cu + r_px) + 1))
            v0, v1 = int(max(0, np.floor(cv - r_px))), int(min(h, np.ceil(cv + r_px) + 1))
            if u0 >= u1 or v0 >= v1:
                return np.zeros((0, 3))
            v, u = np.nonzero(depth[v0:v1, u0:u1] > 0)
            u, v = u + u0, v + v0
        xyz = backproject(K, u, v, depth[v, u])
        local = (xyz - t) @ R  # into the part frame
        near = np.linalg.norm(local - centre_part, axis=1) <= reach  # a cheap sphere test first
        dist, _ = model.tree.query(local[near], distance_upper_bound=radius_m)
        xyz = xyz[np.flatnonzero(near)[np.isfinite(dist)]]
        plane = self.table_plane(sample)
        if plane is not None:
            xyz = xyz[xyz @ plane[:3] + plane[3] > self.settings.table_distance_m]
        for other, T_other in (placed or {}).items():
            if other == part_name or not len(xyz):
                continue
            other_model = self.refiner.icp.model(sample.kit.parts[other])
            R_o, t_o = T_other[:3, :3], T_other[:3, 3]
            dist_o, _ = other_model.tree.query((xyz - t_o) @ R_o, distance_upper_bound=self.settings.placed_m)
            xyz = xyz[~np.isfinite(dist_o)]
        return xyz

    def snap(self, sample, part_name: str, T_cam_part: np.ndarray, search: bool = True,
             placed: dict[str, np.ndarray] | None = None) -> SnapResult:
        """The pose of ``part_name`` fitted to the depth from ``T_cam_part``. ``search=False``: the
        fine pass alone, for a pose already within a few millimetres (one carried to another
        image through the camera poses); the bounds and the depth's veto are the same."""
        s = self.settings
        T0 = np.asarray(T_cam_part, float)
        part = sample.kit.parts[part_name]
        model = self.refiner.icp.model(part)
        d = model.diameter_m
        T, info, n = T0, {}, 0
        before = after = None
        if search:
            T, after, before, info, n = self._search(sample, part_name, T0, d, placed)
        else:
            xyz = self.observed_near(sample, part_name, T0, s.refine_near * d, placed)
            n = len(xyz)
            T_new, info = self.refiner.refine(sample, part_name, xyz, T0, s.refine)
            before = info.get("score_before")
            if info.get("kept"):
                T, after = T_new, info.get("score_after")
        from pvra_viz.kits.symmetry import symmetry_axis

        sym = symmetry_axis(part)
        axis, point = (sym[0], sym[1]) if sym is not None else (np.array([0.0, 0.0, 1.0]), part.mesh.bounding_box.centroid)
        centre_part = part.mesh.bounding_box.centroid
        if search and T is not T0 and s.polish_mm:  # a fine snap keeps to ICP: its pose is the prior
            T = self._polish(sample, part_name, T, T0, _free_moves(T[:3, :3] @ (axis / np.linalg.norm(axis))),
                             centre_part, axis, point, d)
        rested = False
        if s.rest_gap_mm:  # the given pose as well, where nothing fitted better: a drop a little off the table
            T, rested = self._rest_on_table(sample, part_name, T, T0, centre_part, axis, point, d)
        move = axis_move_m(T, T0, axis, point, d / 2)
        if T is T0:
            note = f"not moved: {info.get('reason', 'no better fit')} ({n} points)"
            return SnapResult(T0, False, 0.0, n, before, after, note)
        bound = self.bound_m(d)
        if move > bound:
            return SnapResult(T0, False, move, n, before, after,
                              f"refused: it would move the part {move * 1000:.0f} mm (more than the bound, "
                              f"{bound * 1000:.0f} mm)")
        # The fit score counts the points near the model, whoever's they are: a part mostly hidden
        # under others can fit its neighbours better than its own few pixels. The depth decides.
        q_was, q_now = self.quality(sample, part_name, T0), self.quality(sample, part_name, T)
        was, now = q_was.agreement, q_now.agreement
        if was is not None and (now is None or now < was - s.agreement_drop):
            return SnapResult(T0, False, move, n, before, after,
                              f"refused: the depth agrees less after it ({0 if now is None else now:.0%} of the "
                              f"part's pixels, {was:.0%} before)", q_was, q_now)
        seen, against = q_was.n_agreeing, q_was.n_contradicting
        if against == 0 and seen < s.min_seen_px:
            return SnapResult(T0, False, move, n, before, after,
                              f"not moved: the depth does not contradict it and sees only {seen} of its pixels "
                              f"(a move of {move * 1000:.0f} mm would rest on nothing but its neighbours' points)",
                              q_was, q_now)
        slack = s.rest_tolerance_mm if rested else 0.0  # resting on the table, where the depth cannot tell
        if q_was.cost_mm is not None and q_now.cost_mm is not None \
                and q_now.cost_mm + s.move_cost * move * 1000.0 >= q_was.cost_mm + slack:
            return SnapResult(T0, False, move, n, before, after,
                              f"not moved: the depth fits it no better {move * 1000:.0f} mm away ({q_now.cost_mm:.2f} mm "
                              f"against {q_was.cost_mm:.2f} mm)", q_was, q_now)
        return SnapResult(T, True, move, n, before, after, f"snapped: moved {move * 1000:.1f} mm on {n} points"
                          + (", set down on the table" if rested else ""), q_was, q_now)

    def _polish(self, sample, part_name: str, T: np.ndarray, T0: np.ndarray, moves: list[tuple[str, np.ndarray]],
                centre_part: np.ndarray, axis: np.ndarray, point: np.ndarray, d: float) -> np.ndarray:
        """The pose moved by ``moves`` (("shift" or "turn", a camera-frame direction): a shift along
        it, or a turn about it through the part's centre by the angle that moves its rim, d / 2
        out, as far as the step), in steps halving from ``polish_mm``, to where the rendered model
        fits the depth best (quality.cost_mm), never past the bound from ``T0``. ICP's points near
        the model include its neighbours': a part under one of the same outline (the motor under
        the housing) is pulled along its axis by the other's points, several millimetres, and
        tilted by them, while the rendering's depth says where it ends."""
        from pvra_viz.geometry import rotation_about_axis

        def moved(T_from, kind, direction, signed_step):
            if kind == "shift":
                T_to = T_from.copy()
                T_to[:3, 3] += signed_step * direction
                return T_to
            centre = T_from[:3, :3] @ centre_part + T_from[:3, 3]
            return rotation_about_axis(direction, signed_step / (d / 2), centre) @ T_from

        bound = self.bound_m(d)
        best, step = T, self.settings.polish_mm / 1000.0
        while step >= self.settings.polish_min_mm / 1000.0 - 1e-12:
            coarse = step > self.settings.polish_fine_mm / 1000.0 + 1e-12
            best_cost = self.cost(sample, part_name, best, coarse=coarse)
            for _ in range(4):  # a few passes at this step, while one move still helps
                improved = False
                for kind, direction in moves:
                    for sign in (1.0, -1.0):
                        T_try = moved(best, kind, direction, sign * step)
                        if axis_move_m(T_try, T0, axis, point, d / 2) > bound:
                            continue
                        c = self.cost(sample, part_name, T_try, coarse=coarse)
                        if c < best_cost:
                            best, best_cost, improved = T_try, c, True
                            break
                if not improved:
                    break
            step /= 2
        return best

    def _rest_on_table(self, sample, part_name: str, T: np.ndarray, T0: np.ndarray, centre_part: np.ndarray,
                       axis: np.ndarray, point: np.ndarray, d: float) -> tuple[np.ndarray, bool]:
        """(pose, whether it was set down): ``T`` set down on the frame's table where it nearly
        rests there: a face of the part's convex hull within ``rest_tilt_deg`` of flat and its
        lowest point within ``rest_gap_mm`` of the plane (above or below). The depth of a part
        standing on the table rarely says how far along its sides it reaches (the motor under the
        housing, of the same outline, fits its sides as well 4 mm up as on the table, and tilted
        by 2 degrees); the table does. The part is then slid and turned within the plane to the
        depth's best fit, and kept where the depth's cost rises no more than
        ``rest_tolerance_mm`` over ``T``'s: a part held above the table, with depth that says
        so, stays where the depth puts it."""
        s = self.settings
        plane = self.table_plane(sample)
        if plane is None:
            return T, False
        normals, vertices = self._hull(sample, part_name)
        T_rest = set_down(T, normals, vertices, centre_part, plane, s.rest_tilt_deg, s.rest_gap_mm / 1000.0)
        if T_rest is None or axis_move_m(T_rest, T0, axis, point, d / 2) > self.bound_m(d):
            return T, False
        n = plane[:3] / np.linalg.norm(plane[:3])
        b = perpendicular(n)
        T_rest = self._polish(sample, part_name, T_rest, T0, [("shift", b), ("shift", np.cross(n, b)), ("turn", n)],
                              centre_part, axis, point, d)
        if self.cost(sample, part_name, T_rest) <= self.cost(sample, part_name, T) + s.rest_tolerance_mm:
            return T_rest, True
        return T, False

    def _hull(self, sample, part_name: str) -> tuple[np.ndarray, np.ndarray]:
        """The part's convex hull: its facets' outward normals and its vertices (part frame)."""
        part = sample.kit.parts[part_name]
        hit = self._hulls.get(part_name)
        if hit is None or hit[0] is not part:
            hull = part.mesh.convex_hull
            hit = self._hulls[part_name] = (part, np.asarray(hull.facets_normal, float),
                                            np.asarray(hull.vertices, float))
        return hit[1], hit[2]

    def bound_m(self, d: float) -> float:
        """The farthest a snap moves the axis of a part of diameter ``d`` (metres)."""
        return max(self.settings.max_move * d, self.settings.max_move_m)

    def _search(self, sample, part_name: str, T0: np.ndarray, d: float, placed: dict[str, np.ndarray] | None = None):
        """The coarse multi-start fit from a drop, then the fine pass: (pose, score after, score
        before, the last refinement's info, points fitted); the pose is ``T0`` where nothing fit better."""
        s = self.settings
        T, info, n = T0, {}, 0
        before = after = None
        # The coarse pass must reach as far as a drop can be off (near_m), whatever the part's
        # size: its correspondences go that far plus a tenth of d; the fine pass is refine-X's.
        reach_d = (s.near_m + 0.1 * d) / d
        coarse = replace(s.refine, search_distance=max(s.refine.search_distance, reach_d), search_iterations=10,
                         schedule=(max(0.1, reach_d / 2), 0.05), iterations=8)
        xyz = self.observed_near(sample, part_name, T0, s.near_m + s.near_d * d, placed)
        n = len(xyz)
        from pvra_viz.kits.symmetry import symmetry_axis

        sym = symmetry_axis(sample.kit.parts[part_name])
        axis, point = (sym[0], sym[1]) if sym is not None else (np.array([0.0, 0.0, 1.0]),
                                                                  sample.kit.parts[part_name].mesh.bounding_box.centroid)
        # Starts: the drop, shifted by half its reach along each camera axis, and along the part's
        # own axis by its whole reach (a part stacked on one of the same outline slides along it).
        axis_cam = T0[:3, :3] @ axis
        shifts = [np.zeros(3)] + [sign * s.near_m / 2 * a for a in np.eye(3) for sign in (-1.0, 1.0)] \
            + [sign * s.near_m * axis_cam for sign in (-1.0, 1.0)]
        starts = []
        for shift in shifts:
            starts.append(T0.copy())
            starts[-1][:3, 3] += shift
        # ICP from a drop a large fraction of d away (the sun gear, 27 mm across, dropped 2 cm off)
        # fits whatever surface is nearest; matching the rendered depth finds where the part is.
        matched = []
        if s.template_starts:
            matched = depth_template_starts(self._caster(sample, part_name), sample.K, sample.depth_m, T0,
                                            s.near_m + 0.1 * d, k=s.template_starts, spacing_m=0.15 * d)
            starts += matched
        coarse_fits = []
        for start, (T_new, info) in zip(starts, self.refiner.refine_starts(sample, part_name, xyz, starts, coarse)):
            if before is None:
                before = info.get("score_before")
            score = info.get("score_after") if info.get("kept") else info.get("score_before")
            if score is not None:
                coarse_fits.append((score, len(coarse_fits), T_new if info.get("kept") else start, info))
        if not coarse_fits or before is None or min(c[0] for c in coarse_fits) >= before:
            return T, after, before, (min(coarse_fits, key=lambda c: c[:2])[3] if coarse_fits else info), n
        for T_m in matched:  # a match as found, as well as after the coarse ICP (which can drag it off)
            coarse_fits.append((before, len(coarse_fits), T_m, {}))
        # Fine: the coarse fits the depth fits best (the rendered model against the observed depth,
        # quality.cost_mm) each refined, then the best of those by the same cost. The fit score counts the
        # points near the model whoever's they are, so a part slid onto a neighbour of the same
        # outline (the motor into the housing above it) can score as well as the truth; its
        # rendering then stands where the depth sees past it.
        bound = self.bound_m(d)
        within = [c for c in coarse_fits if axis_move_m(c[2], T0, axis, point, d / 2) <= bound]
        costs = [self.cost(sample, part_name, c[2], coarse=True) for c in within]
        ranked = [c for _, c in sorted(zip(costs, within),
                                       key=lambda z: (z[0], z[1][1]))]
        best = None
        for score, _, T_c, _ in ranked[: s.finalists]:
            near = self.observed_near(sample, part_name, T_c, s.refine_near * d, placed)
            T_f, info_f = self.refiner.refine(sample, part_name, near, T_c, s.refine)
            T_f, score_f = (T_f, info_f.get("score_after")) if info_f.get("kept") else (T_c, score)
            if axis_move_m(T_f, T0, axis, point, d / 2) > self.bound_m(d):
                continue
            # The depth's fit, with a small price on the distance from where the part was put: two
            # poses the depth cannot tell apart (a part hidden but for a few pixels) keep the nearer.
            cost = self.cost(sample, part_name, T_f, coarse=True) + s.move_cost * axis_move_m(T_f, T0, axis, point, d / 2) * 1000.0
            if best is None or cost < best[0]:
                best = (cost, T_f, score_f, info_f, len(near))
        if best is None:  # every fit past the bound: the coarse fit that scored best, for snap() to refuse
            score, _, T_c, info = min(coarse_fits, key=lambda c: c[:2])
            return T_c, score, before, info, n
        cost, T, after, info, n = best
        if s.axial_step_mm:
            T = self._along_axis(sample, part_name, T, T0, axis, point, d, cost)
        return T, after, before, info, n

    def _along_axis(self, sample, part_name: str, T: np.ndarray, T0: np.ndarray, axis: np.ndarray,
                    point: np.ndarray, d: float, cost: float) -> np.ndarray:
        """The fitted pose slid along the part's own axis, within the bound, to where the rendered
        model fits the depth best (with the same price on the move). Parts stacked on one another
        share an outline and an axis (the motor and the housing on it): ICP cannot tell how far
        along it the part is, the rendering can (where the depth sees past the model's end)."""
        s = self.settings
        a = T[:3, :3] @ (axis / np.linalg.norm(axis))
        bound, step = self.bound_m(d), s.axial_step_mm / 1000.0
        best, best_cost = T, cost
        for k in range(1, int(bound / step) + 1):
            for sign in (1.0, -1.0):
                T_try = T.copy()
                T_try[:3, 3] += sign * k * step * a
                move = axis_move_m(T_try, T0, axis, point, d / 2)
                if move > bound:
                    continue
                c = self.cost(sample, part_name, T_try, coarse=True)
                if c + s.move_cost * move * 1000.0 < best_cost:
                    best, best_cost = T_try, c + s.move_cost * move * 1000.0
        return best


def depth_template_starts(caster, K: np.ndarray, depth_m: np.ndarray, T0: np.ndarray, reach_m: float,
                          k: int = 3, spacing_m: float = 0.005, tolerance_mm: float = 10.0,
                          max_pixels: int = 400, steps: int = 8) -> list[np.ndarray]:
    """Up to ``k`` poses near ``T0`` (its rotation; moved up to ``reach_m`` across the image and in
    depth) where the model's depth, rendered once at ``T0`` and shifted over the image, matches the
    observed depth best, at least ``spacing_m`` apart. Each pixel shift (a grid of ``steps`` each
    way) is scored by the mean of |observed - model| capped at ``tolerance_mm``, after the model is
    moved in depth by the median difference: in front of the depth or behind it, a surface that is
    not there costs the cap (a pose hidden behind a surface does not fit better, as it does on
    quality's one-sided cost). The first move of a search, before ICP: about 20 ms at 320x240."""
    K = np.asarray(K, float)
    depth_mm = np.asarray(depth_m, float) * 1000.0
    height, width = depth_mm.shape
    z_centre = float(T0[2, 3])
    if z_centre <= 1e-3:
        return []
    u, v, z = caster.render_depth(K, width, height, T0, pad=True)
    if len(u) < 20:
        return []
    pick = np.linspace(0, len(u) - 1, min(len(u), max_pixels)).astype(int)
    u, v, z_mm = u[pick], v[pick], z[pick].astype(float) * 1000.0
    reach_px = K[0, 0] * reach_m / z_centre
    offsets = np.unique(np.round(np.linspace(-reach_px, reach_px, 2 * steps + 1)).astype(int))
    du, dv = (g.ravel() for g in np.meshgrid(offsets, offsets))
    uu, vv = u[None, :] + du[:, None], v[None, :] + dv[:, None]
    inside = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    observed = np.where(inside, depth_mm[np.clip(vv, 0, height - 1), np.clip(uu, 0, width - 1)], 0.0)
    have = observed > 0
    diff = observed - z_mm[None, :]
    near = have & (np.abs(diff) < reach_m * 1000.0)
    enough = near.sum(1) >= 20
    if not enough.any():
        return []
    with np.errstate(all="ignore"):
        dz = np.nanmedian(np.where(near[enough], diff[enough], np.nan), axis=1)
    cost = (np.minimum(np.abs(diff[enough] - dz[:, None]), tolerance_mm) * have[enough]).sum(1) / have[enough].sum(1)
    du, dv = du[enough], dv[enough]
    out: list[np.ndarray] = []
    for i in np.argsort(cost, kind="stable"):
        z_new = z_centre + dz[i] / 1000.0
        T = T0.copy()  # the pixel shift and the depth move as a translation of the part, at its depth
        T[:3, 3] = T0[:3, 3] * (z_new / z_centre)
        T[0, 3] += du[i] * z_new / K[0, 0]
        T[1, 3] += dv[i] * z_new / K[1, 1]
        if all(np.linalg.norm(T[:3, 3] - other[:3, 3]) >= spacing_m for other in out):
            out.append(T)
            if len(out) >= k:
                break
    return out


def _free_moves(axis_cam: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The polish's moves of a free part: shifts along its axis and two directions across it, and
    turns about the same three."""
    b = perpendicular(axis_cam)
    directions = (axis_cam, b, np.cross(axis_cam, b))
    return [(kind, direction) for kind in ("shift", "turn") for direction in directions]


def set_down(T_cam_part: np.ndarray, facet_normals: np.ndarray, hull_vertices: np.ndarray, centre_part: np.ndarray,
             plane: np.ndarray, max_tilt_deg: float, max_gap_m: float) -> np.ndarray | None:
    """The pose turned (about the part's centre) by the least rotation that lays the hull facet
    facing the plane most squarely flat on it, then moved along the plane's normal until its
    lowest vertex touches the plane; None when no facet is within ``max_tilt_deg`` of flat or the
    lowest vertex was farther than ``max_gap_m`` from the plane. ``plane``: (n, d), n . p + d = 0
    in the camera frame, n pointing to the side the part is on."""
    from scipy.spatial.transform import Rotation

    n = plane[:3] / np.linalg.norm(plane[:3])
    R, t = T_cam_part[:3, :3], T_cam_part[:3, 3]
    normals_cam = facet_normals @ R.T
    facing = normals_cam @ -n
    i = int(np.argmax(facing))
    if facing[i] < np.cos(np.radians(max_tilt_deg)):
        return None
    turn_axis = np.cross(normals_cam[i], -n)
    sin = np.linalg.norm(turn_axis)
    R_turn = np.eye(3) if sin < 1e-12 else \
        Rotation.from_rotvec(turn_axis / sin * np.arctan2(sin, facing[i])).as_matrix()
    centre = R @ centre_part + t
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_turn @ R, R_turn @ (t - centre) + centre
    gap = float(((hull_vertices @ T[:3, :3].T + T[:3, 3]) @ n).min() + plane[3] / np.linalg.norm(plane[:3]))
    if abs(gap) > max_gap_m:
        return None
    T[:3, 3] -= gap * n
    return T


def _table_plane(sample, distance_m: float) -> np.ndarray | None:
    from pvra_viz.models.preprocess import find_table_plane

    depth = sample.depth_m
    v, u = np.nonzero(depth > 0)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(u), min(4000, len(u)), replace=False) if len(u) else np.zeros(0, int)
    return find_table_plane(backproject(np.asarray(sample.K, float), u[pick], v[pick], depth[v[pick], u[pick]]), distance_m)


def _distance_mm(sample) -> np.ndarray:
    from pvra_viz.datasets.gt_info import distance_image

    return distance_image(sample.depth_m.astype(np.float64) * 1000.0, sample.K)
