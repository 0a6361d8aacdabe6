"""One full plan cycle of the paper's Fig. 3: parent target (Eq. 1), child positions in the
AND region (Eq. 2) or the subgoal sequence along the visibility graph, and the Voronoi safe
paths of the first CPS step. Pure; the planner nodes are thin wrappers over `CpsPlanner`.

If the best candidate cannot be reached with the CPS constraints (no subgoal sequence), the
next best eligible candidate is tried, up to `max_target_tries`; the candidates' order is
Eq. (1) for the `eq1` rule, or shortest travel for `nearest_frontier` (explore_lite's rule,
with the same CPS constraints).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
import time

import numpy as np

from cps_msgs_py.grid import GridMap
from cps_planner.core.child import ChildParams
from cps_planner.core.parent import ParentParams, ParentPlan, ParentPlanner, PlanningError
from cps_planner.core.paths import path_planner, PathError, PathParams, SafePath
from cps_planner.core.subgoal import PlanStep, SubgoalParams, SubgoalPlan, SubgoalPlanner
from cps_planner.core.visibility import VisibilityParams

PARENT_RULES = ('eq1', 'nearest_frontier')


@dataclass(frozen=True)
class PlannerParams:
    parent: ParentParams = field(default_factory=ParentParams)
    child: ChildParams = field(default_factory=ChildParams)
    visibility: VisibilityParams = field(default_factory=VisibilityParams)
    subgoal: SubgoalParams = field(default_factory=SubgoalParams)
    paths: PathParams = field(default_factory=PathParams)
    parent_rule: str = 'eq1'
    max_target_tries: int = 5
    narrow_radius_m: float = 0.0     # the last resort's clearance (0: none), see CpsPlanner
    narrow_max_sigma_m: float = 0.05  # ... only while the parent's position sigma is this
    close_min_range_m: float = 0.0   # the last resort's least child-station distance (m;
    #                                  0 or >= visibility.min_range_m: none), see _subgoal_planners
    min_separation_last_m: float = 0.0  # the last tier's least child-child distance (m;
    #                                  0 or >= child.min_separation_m: none)
    retreat_tries: int = 0           # retreat stations tried when nothing is reachable (0: off)
    retreat_radius_m: float = 1.0    # a retreat moves at least this far; once per place

    def __post_init__(self):
        if self.parent_rule not in PARENT_RULES:
            raise PlanningError('parent_rule', self.parent_rule, f'must be one of {PARENT_RULES}')
        if not isinstance(self.max_target_tries, int) or self.max_target_tries < 1:
            raise PlanningError('max_target_tries', self.max_target_tries, 'must be an int >= 1')
        r = self.narrow_max_sigma_m
        if not isinstance(r, (int, float)) or isinstance(r, bool) or math.isnan(r) or r < 0:
            raise PlanningError('narrow_max_sigma_m', r, 'must be a number >= 0 m (inf: any)')
        if not isinstance(self.retreat_tries, int) or isinstance(self.retreat_tries, bool) \
                or self.retreat_tries < 0:
            raise PlanningError('retreat_tries', self.retreat_tries, 'must be an int >= 0')
        for name in ('narrow_radius_m', 'min_separation_last_m', 'retreat_radius_m',
                     'close_min_range_m'):
            r = getattr(self, name)
            if not isinstance(r, (int, float)) or isinstance(r, bool) or \
                    not math.isfinite(r) or r < 0:
                raise PlanningError(name, r, 'must be a finite number >= 0 m')


@dataclass(frozen=True)
class CyclePlan:
    """The result of one plan cycle.

    state: 'planned' (steps lead to the target), 'done' (nothing left worth a scan) or
    'unreachable' (no candidate reachable under the CPS constraints; reason says why).
    steps: the subgoal planner's steps (parent station + children positions each), the
    target last. paths: robot name -> SafePath of its first-step move (children by index
    name 'child<k>' as given to `plan`). stages_ms: per stage, 'total_ms' included.
    """

    state: str
    reason: str
    parent: ParentPlan
    subgoal: SubgoalPlan | None
    target_xy: tuple[float, float] | None
    target_rank: int | None
    steps: tuple
    paths: dict
    stages_ms: dict

    @property
    def subgoal_retrieval(self) -> bool:
        return bool(self.subgoal is not None and self.subgoal.used_subgoals)

    @property
    def stations_xy(self) -> np.ndarray:
        return np.array([s.parent_xy for s in self.steps]).reshape(-1, 2)

    def children_xy(self, k: int) -> np.ndarray:
        """(S, 2) child k's position for every step."""
        return np.array([s.children_xy[k] for s in self.steps]).reshape(-1, 2)


def candidate_order(plan: ParentPlan, rule: str) -> np.ndarray:
    """Indices of the eligible candidates, best first, under `rule`; reserve candidates
    (`ParentPlan.reserve`) after the others."""
    idx = np.flatnonzero(plan.eligible)
    if idx.size == 0:
        return idx
    key = -plan.score[idx] if rule == 'eq1' else plan.travel_m[idx]
    reserve = getattr(plan, 'reserve', None)
    if reserve is not None:
        return idx[np.lexsort((key, reserve[idx]))]
    return idx[np.argsort(key, kind='stable')]


class CpsPlanner:
    """Constructor stores parameters; `plan` runs one cycle and returns a `CyclePlan`."""

    def __init__(self, params: PlannerParams | None = None, seed: int = 0):
        self.params = params or PlannerParams()
        self.seed = int(seed)
        self.parent_planner = ParentPlanner(self.params.parent)
        self.subgoal_planner = SubgoalPlanner(self.params.subgoal, self.params.child,
                                              self.params.visibility, self.seed)
        self._relaxed: dict = {}
        self._narrow: CpsPlanner | None = None
        self._conf_analysis = None
        self._narrow_cache = None
        self._retreats: list = []          # (from_xy, to_xy) of the retreats planned

    def narrow_allowed(self, parent_cov) -> bool:
        """The narrow clearance is a last resort only while the parent's position is known
        well: 0.25 m leaves 0.05 m over the simulated 0.2 m footprint (plus the cell a
        cell-edge wall is drawn thick), and the robots drive on their estimates. The core's
        `narrow_max_sigma_m` is 0.05 m; the planner nodes' is 0.1 m, measured with three
        children (willow_office seeds 1 and 2: 0.991 and 0.990, no collision). parent_cov:
        (4, 4) x, y, z, yaw or ROS (6, 6); None counts as an exact pose."""
        if self.narrow() is None:
            return False
        if parent_cov is None:
            return True
        c = np.asarray(parent_cov, dtype=float)
        if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] < 2 or not np.isfinite(c[:2, :2]).all():
            return False
        return math.sqrt(max(c[0, 0], c[1, 1], 0.0)) <= self.params.narrow_max_sigma_m

    def narrow(self):
        """The planner of the last resort: the same, with every robot's clearance
        `narrow_radius_m` instead of the map's robot radius (None when that is off or not
        smaller). A 0.3 m clearance over a map whose walls stand a cell thick (a face on a
        cell edge puts half its returns in the cell in front) needs a door drawn 7 cells
        wide, 0.9 m of doorway; a team that starts in a room behind a 0.8 m door never
        leaves it. The narrow planner is asked only when the configured one has nothing to
        plan, so the campaign is the same until it would have ended."""
        r, base = self.params.narrow_radius_m, self.params.parent.map.robot_radius_m
        if not 0.0 < r < base - 1e-9:
            return None
        if self._narrow is None:
            m = replace(self.params.parent.map, robot_radius_m=float(r))
            self._narrow = CpsPlanner(replace(self.params, narrow_radius_m=0.0,
                                              parent=replace(self.params.parent, map=m)),
                                      seed=self.seed)
        return self._narrow

    def _subgoal_planners(self):
        """The subgoal planner, then ones whose children may be less spread in angle, then
        (the last resort) one whose robot-to-robot sight lines may pass a wall by less than
        the sight margin: a parent in a doorway sees the corridor through a gap that the
        margin narrows, often to nothing, and without it the campaign ends there. The total
        station's measurement then checks the real line of sight (a missing one is
        retried). Last, with `close_min_range_m`, the children may stand closer to the
        stations (first with the configured spread and sight margin, then with both
        relaxed): a parent in a small room, a few metres from the door it came in by, has
        no cell outside the configured distance of both stations that both see, so no step
        out (willow_office over DDS with exact poses ended so at coverage 0.981). The
        measurement checks the total station's real minimum range."""
        yield self.subgoal_planner
        base = self.params.child.min_line_angle_rad
        child = self.params.child
        for deg in (10.0, 5.0):
            if math.radians(deg) < base - 1e-9:
                key = ('relaxed', deg)
                if key not in self._relaxed:
                    child = replace(self.params.child, min_line_angle_rad=math.radians(deg))
                    self._relaxed[key] = SubgoalPlanner(self.params.subgoal, child,
                                                        self.params.visibility, self.seed)
                child = self._relaxed[key].child_planner.params
                yield self._relaxed[key]
        vis = self.params.visibility
        if vis.sight_margin_cells > 0:
            key = ('sight', 0)
            if key not in self._relaxed:
                self._relaxed[key] = SubgoalPlanner(
                    self.params.subgoal, child, replace(vis, sight_margin_cells=0), self.seed)
            yield self._relaxed[key]
        close = self.params.close_min_range_m
        if 0.0 < close < vis.min_range_m - 1e-9:
            near = replace(vis, min_range_m=float(close))
            tiers = [(('close', 0), self.params.child, near)]
            if child is not self.params.child or vis.sight_margin_cells > 0:
                tiers.append((('close', 1), child, replace(near, sight_margin_cells=0)))
            for key, ch, v in tiers:
                if key not in self._relaxed:
                    self._relaxed[key] = SubgoalPlanner(self.params.subgoal, ch, v, self.seed)
                yield self._relaxed[key]
        # the very last: the children closer to each other (`min_separation_last_m`), with
        # everything above relaxed too - three children in a room whose door leaves an AND
        # region too small for them a metre apart (willow_office, 3 children, seed 2)
        sep = self.params.min_separation_last_m
        if 0.0 < sep < child.min_separation_m - 1e-9:
            key = ('separation', 0)
            if key not in self._relaxed:
                v = replace(vis, sight_margin_cells=0)
                if 0.0 < close < vis.min_range_m - 1e-9:
                    v = replace(v, min_range_m=float(close))
                self._relaxed[key] = SubgoalPlanner(
                    self.params.subgoal, replace(child, min_separation_m=float(sep)), v,
                    self.seed)
            yield self._relaxed[key]

    def plan_parent(self, grid: GridMap, parent_xy, scanned_xy=None, parent_cov=None
                    ) -> tuple[ParentPlan, np.ndarray]:
        """The parent half: Eq. (1) over the candidates, and the eligible candidates' (K, 2)
        positions ranked best first under the parent rule. scanned_xy: the stations scanned
        so far ((M, 2) m; their candidates are not eligible)."""
        try:
            pp = self.parent_planner.plan(grid, parent_xy, seed=self.seed,
                                          scanned_xy=scanned_xy)
        except PlanningError as e:
            # a parent the narrow clearance took where the configured one finds no
            # traversable cell: plan it out with the narrow clearance
            # (whatever its sigma now: stuck there, the campaign could only fail)
            if e.field != 'parent_xy' or 'stuck' not in str(e) or self.narrow() is None:
                raise
            self._conf_analysis = self.analyze(grid)
            try:
                npp, n_ranked = self.narrow().plan_parent(grid, parent_xy, scanned_xy)
            except PlanningError:
                raise e from None
            npp.stages_ms['narrow'] = npp.stages_ms.get('total', 0.0)
            return npp, n_ranked
        self._conf_analysis = pp.analysis
        ranked = np.zeros((0, 2)) if pp.done else \
            pp.candidates_xy[candidate_order(pp, self.params.parent_rule)]
        narrow = self.narrow()
        if not self.narrow_allowed(parent_cov) or \
                len(ranked) >= max(self.params.parent.min_candidates, 1):
            return pp, ranked
        # few or no candidates: those the narrow clearance adds go after them (the child half
        # tries every candidate with the configured clearance before the narrow one)
        try:
            npp, n_ranked = narrow.plan_parent(grid, parent_xy, scanned_xy)
        except PlanningError:
            return pp, ranked
        if npp.done:
            return pp, ranked
        if pp.done:
            npp.stages_ms['narrow'] = npp.stages_ms.get('total', 0.0)
            return npp, n_ranked
        if len(ranked):
            d = np.hypot(n_ranked[:, None, 0] - ranked[None, :, 0],
                         n_ranked[:, None, 1] - ranked[None, :, 1]).min(axis=1)
            n_ranked = n_ranked[d > self.params.parent.rescan_radius_m]
        pp.stages_ms['narrow'] = npp.stages_ms.get('total', 0.0)
        return pp, np.vstack([ranked, n_ranked])

    def analyze(self, grid: GridMap):
        """The map analysis both halves share (the parent planner's own, cropped)."""
        from cps_planner.core.maps import analyze

        return analyze(grid, self.params.parent.map, crop=True)

    def _plan_team_tiers(self, analysis, parent_xy, children_xy, ranked_xy, child_names=None,
                         parent_cov=None, blocked_lines=None):
        """`plan_team` without the retreat: the configured clearance, then the narrow one."""
        error = None
        try:
            out = self._plan_team(analysis, parent_xy, children_xy, ranked_xy, child_names,
                                  parent_cov, blocked_lines)
        except PlanningError as e:
            # a robot the narrow clearance took where the configured one finds it stuck
            # (whatever the sigma now: stuck there, the campaign could only fail)
            if self.narrow() is None or len(ranked_xy) == 0:
                raise
            error, out = e, ('unreachable', str(e), None, None, None, (), {}, {})
        narrow = self.narrow()
        if error is None and (
                out[0] != 'unreachable' or len(ranked_xy) == 0 or narrow is None or
                analysis.params.robot_radius_m <= narrow.params.parent.map.robot_radius_m or
                not (self.narrow_allowed(parent_cov) or
                     self._any_stuck(analysis, parent_xy, children_xy))):
            return out
        # the last resort: every robot with the narrow clearance (analysed on the same grid)
        t0 = time.perf_counter()
        n_ana = self.narrow_analysis(analysis)
        res = narrow._plan_team(n_ana, parent_xy, children_xy, ranked_xy, child_names,
                                parent_cov, blocked_lines)
        stages = dict(out[7])
        for k, v in res[7].items():
            stages[f'narrow_{k}'] = v
        stages['narrow_ms'] = (time.perf_counter() - t0) * 1e3
        stages['team_ms'] = stages.get('team_ms', 0.0) + stages['narrow_ms']
        if res[0] != 'planned':
            if error is not None:
                raise error
            r = narrow.params.parent.map.robot_radius_m
            return (out[0], f'{out[1]} (and with every robot\'s clearance down to {r:g} m: '
                    f'{res[1]})', *out[2:7], stages)
        return (*res[:7], stages)

    def plan_team(self, analysis, parent_xy, children_xy, ranked_xy, child_names=None,
                  parent_cov=None, blocked_lines=None):
        """The child half: the first ranked target reachable with the CPS constraints, its
        subgoal steps (each with Eq. (2) child positions) and the first step's safe paths.
        parent_cov: the parent's pose covariance now ((4, 4) x, y, z, yaw or ROS (6, 6);
        m², rad²), used by the 'error_aware' child strategy (None: an exact pose).
        blocked_lines: sight lines the total station found blocked ((M, 2, 2), station xy
        and child xy, m; `ChildPlanner.set_blocked`). Returns (state, reason, subgoal plan,
        target_xy, rank, steps, paths, stages_ms); rank is -1 for a retreat.

        The retreat (`retreat_tries` > 0): when no ranked candidate is reachable from where
        the parent stands (a parent in a small room, no cell beyond the door for the
        children that both it and a station outside see), the parent moves, with the
        children where they are, to the most open traversable cell from which it sees every
        child (all of them were measured from here, so they are landmarks already), and
        plans from there. Once per place: not from within `retreat_radius_m` of an earlier
        retreat's start or end."""
        out = self._plan_team_tiers(analysis, parent_xy, children_xy, ranked_xy, child_names,
                                    parent_cov, blocked_lines)
        if out[0] != 'unreachable' or len(ranked_xy) == 0 or self.params.retreat_tries <= 0:
            return out
        t0 = time.perf_counter()
        res = self._retreat(analysis, parent_xy, children_xy, child_names, parent_cov,
                            blocked_lines)
        stages = dict(out[7])
        stages['retreat_ms'] = (time.perf_counter() - t0) * 1e3
        stages['team_ms'] = stages.get('team_ms', 0.0) + stages['retreat_ms']
        if res is None:
            return out
        sub, q, steps, paths = res
        stages['retreat'] = 1.0
        return 'planned', '', sub, q, -1, steps, paths, stages

    def _retreat(self, analysis, parent_xy, children_xy, child_names, parent_cov,
                 blocked_lines):
        """(subgoal plan, target, steps, paths) of a retreat, or None (see `plan_team`)."""
        from cps_planner.core.visibility import components, visibility_field

        p = self.params
        px = np.asarray(parent_xy, dtype=float).reshape(2)
        kids = np.asarray(children_xy, dtype=float).reshape(-1, 2)
        if not (np.isfinite(px).all() and np.isfinite(kids).all()):
            return None
        rr = p.retreat_radius_m
        same = [b for a, b, k in self._retreats if np.hypot(*(px - a)) < 0.05 and
                k.shape == kids.shape and np.abs(k - kids).max() < 0.05]
        if not same and any(np.hypot(*(px - a)) < rr or np.hypot(*(px - b)) < rr
                            for a, b, _ in self._retreats):
            return None
        vis = p.visibility
        comps = components(analysis)
        lab = comps.label_at(analysis, px)
        if lab == 0:
            return None
        g = analysis.grid
        reach = comps.labels == lab

        def most_open(mask, spacing):
            """The cells of `mask` at least retreat_radius_m from the parent, most open
            first, `spacing` apart, at most retreat_tries of them."""
            jj, ii = np.nonzero(mask)
            x, y = g.cell_to_world(ii, jj)
            xy = np.stack([np.atleast_1d(np.asarray(x, float)),
                           np.atleast_1d(np.asarray(y, float))], axis=1)
            far = np.hypot(xy[:, 0] - px[0], xy[:, 1] - px[1]) >= rr
            xy, clear = xy[far], analysis.clearance_m[jj[far], ii[far]]
            out: list = []
            for k in np.argsort(-clear, kind='stable'):
                if all(np.hypot(*(xy[k] - q)) >= spacing for q in out):
                    out.append(xy[k])
                    if len(out) >= p.retreat_tries:
                        break
            return out

        if same:                  # asked again from the same state: the same retreat
            picks = list(same[:1])
        else:
            # first where it sees every child (they stay, landmarks already), then anywhere
            # it sees from here within the total station's range (the children re-placed)
            sees_all = reach.copy()
            for c in kids:
                sees_all &= visibility_field(analysis, c, vis.max_range_m, vis.min_range_m,
                                             vis.unknown_blocks_sight)
            picks = most_open(sees_all, rr)
            seen = reach & visibility_field(analysis, px, vis.max_range_m, rr,
                                            vis.unknown_blocks_sight)
            picks += most_open(seen & ~sees_all, max(rr, 2.0))
        if not picks:
            return None
        names = list(child_names) if child_names is not None else \
            [f'child{k + 1}' for k in range(kids.shape[0])]
        for planner in self._subgoal_planners():
            planner.child_planner.set_prior(px, parent_cov)
            planner.child_planner.set_blocked(blocked_lines)
            for q in picks:
                cp = planner.child_planner.plan(analysis, px, q, kids)
                if not cp.valid:
                    continue
                step = PlanStep(from_xy=px, parent_xy=q, children_xy=cp.targets_xy,
                                child_plan=cp, leg_xy=np.array([px, q]),
                                arc_m=float(np.hypot(*(q - px))), is_vertex=True)
                paths: dict = {}
                pp = path_planner(analysis, p.paths)
                try:
                    for name, a, b in [('parent', px, q)] + [
                            (names[c], kids[c], cp.targets_xy[c]) for c in range(len(kids))]:
                        if np.hypot(*(np.asarray(b) - a)) >= 1e-6:
                            paths[name] = pp.plan(a, b)
                except PathError:
                    continue
                sub = SubgoalPlan(steps=(step,), path_xy=np.array([px, q]), graph=None,
                                  reachable=True, reason='', used_subgoals=False)
                if not same:
                    self._retreats.append((px.copy(), np.asarray(q, float).copy(),
                                           kids.copy()))
                return sub, (float(q[0]), float(q[1])), (step,), paths
        return None

    @staticmethod
    def _any_stuck(analysis, parent_xy, children_xy) -> bool:
        """Whether a robot stands where `analysis` has no traversable cell within its
        radius + one cell (the narrow clearance took it there)."""
        xy = np.vstack([np.asarray(parent_xy, float).reshape(1, 2),
                        np.asarray(children_xy, float).reshape(-1, 2)])
        if not np.isfinite(xy).all():
            return False
        i, j = analysis.grid.world_to_cell(xy[:, 0], xy[:, 1])
        return any(analysis.nearest_traversable(int(a), int(b)) is None
                   for a, b in zip(np.atleast_1d(i), np.atleast_1d(j)))

    def _plan_team(self, analysis, parent_xy, children_xy, ranked_xy, child_names=None,
                   parent_cov=None, blocked_lines=None):
        t0 = time.perf_counter()
        p = self.params
        kids = np.asarray(children_xy, dtype=float).reshape(-1, 2)
        names = list(child_names) if child_names is not None else \
            [f'child{k + 1}' for k in range(kids.shape[0])]
        px = np.asarray(parent_xy, dtype=float)
        stages: dict[str, float] = {}
        reasons, sub, chosen = [], None, None
        # the children's angular spread is relaxed step by step (never below 5 deg; the
        # localizer refuses 1 deg) when no candidate is reachable with the configured one
        for planner in self._subgoal_planners():
            planner.child_planner.set_prior(px, parent_cov)
            planner.child_planner.set_blocked(blocked_lines)
            for rank, target in enumerate(np.asarray(ranked_xy)[:p.max_target_tries]):
                sub = planner.plan(analysis, px, target, kids)
                for name, v in sub.stages_ms.items():
                    stages[f'sub_{name}'] = stages.get(f'sub_{name}', 0.0) + v
                if sub.reachable and sub.steps:
                    chosen = (rank, target)
                    break
                ang = math.degrees(planner.child_planner.params.min_line_angle_rad)
                margin = planner.child_planner.visibility.sight_margin_cells
                near = planner.child_planner.visibility.min_range_m
                reasons.append(((ang, margin, near),
                                f'candidate {rank} at ({target[0]:.2f}, {target[1]:.2f}) '
                                f'(children >= {ang:.0f} deg apart): {sub.reason}'))
            if chosen is not None:
                break
        stages['subgoal_ms'] = (time.perf_counter() - t0) * 1e3
        if chosen is None:
            stages['team_ms'] = stages['subgoal_ms']
            # the reasons under the configured spread; the relaxed tries only add how many
            first = [r for r in reasons if r[0] == reasons[0][0]] if reasons else []
            why = '; '.join(r[1] for r in first) or 'no eligible candidate'
            if len(reasons) > len(first):
                (ang, margin, near), (_, base, base_near) = reasons[-1][0], reasons[0][0]
                why += (f' (and the same {len(first)} candidate(s) with the children down to '
                        f'{ang:.0f} deg apart' + (f' and sight lines passing walls closer '
                                                  f'than {base} cell(s)' if margin < base
                                                  else '')
                        + (f' and the children down to {near:g} m from the stations'
                           if near < base_near else '') + ': none reachable)')
            return 'unreachable', why, sub, None, None, (), {}, stages
        rank, target = chosen
        t1 = time.perf_counter()
        first = sub.steps[0]
        planner = path_planner(analysis, p.paths)
        paths: dict[str, SafePath] = {}
        moves = [('parent', px, first.parent_xy)] + [
            (names[c], kids[c], first.children_xy[c]) for c in range(kids.shape[0])]
        for name, a, b in moves:
            if np.hypot(*(np.asarray(b) - a)) < 1e-6:
                continue
            try:
                paths[name] = planner.plan(a, b)
            except PathError as e:
                stages['team_ms'] = (time.perf_counter() - t0) * 1e3
                return 'unreachable', f'no safe path for {name}: {e}', sub, None, None, (), \
                    {}, stages
        stages['paths_ms'] = (time.perf_counter() - t1) * 1e3
        stages['team_ms'] = (time.perf_counter() - t0) * 1e3
        return 'planned', '', sub, (float(target[0]), float(target[1])), int(rank), \
            sub.steps, paths, stages

    def plan(self, grid: GridMap, parent_xy, children_xy, child_names=None,
             parent_cov=None, scanned_xy=None, blocked_lines=None) -> CyclePlan:
        """Both halves in one call (what planner_node composes from its two nodes);
        parent_cov and blocked_lines as for `plan_team`, scanned_xy as for `plan_parent`."""
        t0 = time.perf_counter()
        pp, ranked = self.plan_parent(grid, parent_xy, scanned_xy, parent_cov)
        stages = {f'parent_{k}': v for k, v in pp.stages_ms.items()}
        if pp.done:
            stages['total_ms'] = (time.perf_counter() - t0) * 1e3
            return CyclePlan('done', pp.reason, pp, None, None, None, (), {}, stages)
        # the child half starts from the configured analysis, as child_planner_node does,
        # also when the parent half had to plan with the narrow clearance
        state, reason, sub, target, rank, steps, paths, st = self.plan_team(
            self._conf_analysis, pp.parent_xy, children_xy, ranked, child_names, parent_cov,
            blocked_lines)
        stages.update(st)
        stages['total_ms'] = (time.perf_counter() - t0) * 1e3
        return CyclePlan(state, reason, pp, sub, target, rank, steps, paths, stages)

    def safe_path(self, grid_or_analysis, start_xy, goal_xy) -> SafePath:
        """A Voronoi safe path on a map (for the get_plan service)."""
        from cps_planner.core.maps import analyze, MapAnalysis

        ana = grid_or_analysis if isinstance(grid_or_analysis, MapAnalysis) else \
            analyze(grid_or_analysis, self.params.parent.map, crop=True)
        a = np.asarray(start_xy, dtype=float)
        b = np.asarray(goal_xy, dtype=float)
        if np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.hypot(*(b - a)) < 0.01:
            # already there: no detour over the roadmap
            return SafePath(xy=np.array([a, b]), length_m=float(np.hypot(*(b - a))),
                            min_clearance_m=float('nan'), direct=True, stages_ms={})
        try:
            return path_planner(ana, self.params.paths).plan(a, b)
        except PathError:
            narrow = self.narrow()
            if narrow is None or \
                    ana.params.robot_radius_m <= narrow.params.parent.map.robot_radius_m:
                raise
            # a move the narrow planner planned (a door the map draws narrow)
            return path_planner(self.narrow_analysis(ana), self.params.paths).plan(a, b)

    @property
    def conf_analysis(self):
        """The map analysis of the last `plan_parent` with the configured clearance."""
        return self._conf_analysis

    def narrow_analysis(self, analysis):
        """`analysis`'s grid analysed with the narrow clearance (cached for the last one)."""
        from cps_planner.core.maps import analyze

        if self._narrow_cache is None or self._narrow_cache[0] is not analysis:
            self._narrow_cache = (analysis, analyze(analysis.grid,
                                                    self.narrow().params.parent.map))
        return self._narrow_cache[1]
