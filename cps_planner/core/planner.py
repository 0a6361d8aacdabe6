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
from cps_planner.core.subgoal import SubgoalParams, SubgoalPlan, SubgoalPlanner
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

    def __post_init__(self):
        if self.parent_rule not in PARENT_RULES:
            raise PlanningError('parent_rule', self.parent_rule, f'must be one of {PARENT_RULES}')
        if not isinstance(self.max_target_tries, int) or self.max_target_tries < 1:
            raise PlanningError('max_target_tries', self.max_target_tries, 'must be an int >= 1')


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

    def _subgoal_planners(self):
        """The subgoal planner, then ones whose children may be less spread in angle, then
        (the last resort) one whose robot-to-robot sight lines may pass a wall by less than
        the sight margin: a parent in a doorway sees the corridor through a gap that the
        margin narrows, often to nothing, and without it the campaign ends there. The total
        station's measurement then checks the real line of sight (a missing one is
        retried)."""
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
        if self.params.visibility.sight_margin_cells > 0:
            key = ('sight', 0)
            if key not in self._relaxed:
                vis = replace(self.params.visibility, sight_margin_cells=0)
                self._relaxed[key] = SubgoalPlanner(self.params.subgoal, child, vis,
                                                    self.seed)
            yield self._relaxed[key]

    def plan_parent(self, grid: GridMap, parent_xy, scanned_xy=None
                    ) -> tuple[ParentPlan, np.ndarray]:
        """The parent half: Eq. (1) over the candidates, and the eligible candidates' (K, 2)
        positions ranked best first under the parent rule. scanned_xy: the stations scanned
        so far ((M, 2) m; their candidates are not eligible)."""
        pp = self.parent_planner.plan(grid, parent_xy, seed=self.seed, scanned_xy=scanned_xy)
        if pp.done:
            return pp, np.zeros((0, 2))
        return pp, pp.candidates_xy[candidate_order(pp, self.params.parent_rule)]

    def analyze(self, grid: GridMap):
        """The map analysis both halves share (the parent planner's own, cropped)."""
        from cps_planner.core.maps import analyze

        return analyze(grid, self.params.parent.map, crop=True)

    def plan_team(self, analysis, parent_xy, children_xy, ranked_xy, child_names=None,
                  parent_cov=None, blocked_lines=None):
        """The child half: the first ranked target reachable with the CPS constraints, its
        subgoal steps (each with Eq. (2) child positions) and the first step's safe paths.
        parent_cov: the parent's pose covariance now ((4, 4) x, y, z, yaw or ROS (6, 6);
        m², rad²), used by the 'error_aware' child strategy (None: an exact pose).
        blocked_lines: sight lines the total station found blocked ((M, 2, 2), station xy
        and child xy, m; `ChildPlanner.set_blocked`). Returns (state, reason, subgoal plan, target_xy, rank, steps, paths, stages_ms)."""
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
                reasons.append(((ang, margin),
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
                (ang, margin), base = reasons[-1][0], reasons[0][0][1]
                why += (f' (and the same {len(first)} candidate(s) with the children down to '
                        f'{ang:.0f} deg apart' + (f' and sight lines passing walls closer '
                                                  f'than {base} cell(s)' if margin < base
                                                  else '') + ': none reachable)')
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
        pp, ranked = self.plan_parent(grid, parent_xy, scanned_xy)
        stages = {f'parent_{k}': v for k, v in pp.stages_ms.items()}
        if pp.done:
            stages['total_ms'] = (time.perf_counter() - t0) * 1e3
            return CyclePlan('done', pp.reason, pp, None, None, None, (), {}, stages)
        state, reason, sub, target, rank, steps, paths, st = self.plan_team(
            pp.analysis, pp.parent_xy, children_xy, ranked, child_names, parent_cov,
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
        return path_planner(ana, self.params.paths).plan(a, b)
