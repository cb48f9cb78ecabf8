"""The CEPS tuner node: the Adapt action and online LCEPS adaptation to the targets seen on /goal.

Adapt (`/ceps_tuner/adapt`): tune the policy for a target (iterations or time, method); feedback each
iteration; cancellation between iterations; result = cost before/after, the checked cost and the new
version.  Online mode (parameter `online`): every target on /goal is queued and, once the policy node's
episode to it is over, adapted with LCEPS while the policy node keeps controlling.  Candidates are scored
with batched in-process rollouts on the plant model (ceps_tuner.tuning); an improving candidate is
checked by one real episode through the simulator, then saved atomically and published on
/policy/parameters (a sparse update against the running version).  Nothing else touches the running
policy, so a rejected candidate leaves it as it was.

A changed arm (parameters drift.*, reach_cli.drift): every /arm/episode_result of the policy
node is compared with the cost the tuner's model predicts for the same target and version;
after drift.episodes mismatches in a row (beyond drift.tolerance) the tuner reads those
episodes' bags, identifies the arm (arm_sim.identify), searches the output adapter on the
identified model (reach_cli.adaptation), checks the candidate by real episodes to the
mismatching targets and publishes it as a version like any other; the identified arm is then
its model (saved beside the versions for a restart).
"""

from __future__ import annotations

import collections
import math
import queue
import sys
import threading
import time

import numpy as np
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.node import Node
from std_msgs.msg import UInt32

from adaptive_reach.action import Adapt
from adaptive_reach.msg import EpisodeResult, PolicyParameters
from arm_sim.reach_server import ReachServer, sleep_async
from reach_ros import convert
from xcsf_policy.files import default_policy_path, latest_saved_policy
from xcsf_policy.policy import PolicyFileError, XCSFPolicy

from .cem import CEMSettings
from .online import Candidate, OnlineAdapter
from .tuning import METHODS, TUNE_PROFILES

#: The online settings: tune's default profile (measured best, docs/tuning.md) with fewer
#: iterations, so that a goal gets its version within a minute; the paper's stay one parameter set away
#: (weighting binary, goal_weight 0, cem.* CEMSettings()).
ONLINE = TUNE_PROFILES["default"]
ONLINE_ITERATIONS = 20


class CEPSTunerNode(Node):
    """Thin ROS wrapper of ceps_tuner.online.OnlineAdapter."""

    #: SingleThreadedExecutor: rclpy 7.1's EventsExecutor re-runs a task awaiting an unfinished future
    #: in a tight loop (ros2/rclpy#1405), and the tuner's Adapt action awaits its tuning thread and its
    #: check episode (it is not on the control loop's hot path)
    executor_kind = "single"

    def __init__(self, **kwargs):
        super().__init__("ceps_tuner", **kwargs)
        d = self.declare_parameter
        d("policy_file", default_policy_path(), ParameterDescriptor(description="the policy the policy node runs"))
        d("online", True, ParameterDescriptor(description="adapt to every target seen on /goal"))
        d("method", "lceps", ParameterDescriptor(description="online method: lceps or gceps"))
        d("iterations", ONLINE_ITERATIONS, ParameterDescriptor(description="online: CEPS iterations per target"))
        d("time_limit", 0.0, ParameterDescriptor(description="online: seconds of tuning per target (0 = none)"))
        d("save_dir", "policies/versions", ParameterDescriptor(description="every accepted version goes here"))
        d("seed", 0, ParameterDescriptor(description="seed of the tuner's generator"))
        d("resume", False, ParameterDescriptor(
            description="a restart: start from the latest version saved in save_dir (>= resume_min_version "
                        "and newer than policy_file's) and send it to a policy node running an older one"))
        d("resume_min_version", 0, ParameterDescriptor(
            description="resume: the lowest saved version to consider (bringup: past those of earlier runs)"))
        d("check_episode", True, ParameterDescriptor(description="check candidates by a real episode"))
        d("weighting", ONLINE.weighting, ParameterDescriptor(
            description="LCEPS weights: binary (the paper), share (classifiers the L movements use move less), "
                        "exclusive (they do not move) or protected (every matched classifier moves, only in "
                        "directions the L movements do not see: the default, it keeps the rest of the workspace)"))
        d("goal_weight", ONLINE.goal_weight, ParameterDescriptor(
            description="search cost J + goal_weight x closest approach to the goal set (m); 0 = the paper's "
                        "(with it a goal the policy misses is 'solved' by not moving: J 0)"))
        convert.declare_dataclass_parameters(self, CEMSettings, prefix="cem.", defaults=ONLINE.cem)
        cem = convert.dataclass_from_parameters(self, CEMSettings, prefix="cem.")
        path = self.get_parameter("policy_file").value
        try:
            policy = XCSFPolicy.load(path)
        except PolicyFileError as exc:
            raise SystemExit(f"ceps_tuner: cannot start: {exc}") from None
        self.resumed = False       # resumed from a saved version not yet known to run on the policy node
        if self.get_parameter("resume").value:
            floor = max(int(self.get_parameter("resume_min_version").value), policy.version + 1)
            saved, saved_path = latest_saved_policy(self.get_parameter("save_dir").value, floor, like=policy)
            if saved is not None:
                self.get_logger().info(f"resumed: version {saved.version} from {saved_path}")
                policy, path, self.resumed = saved, str(saved_path), True
        self.adapter = OnlineAdapter(policy, self.get_parameter("save_dir").value, cem=cem,
                                     seed=int(self.get_parameter("seed").value),
                                     weighting=self.get_parameter("weighting").value,
                                     goal_weight=float(self.get_parameter("goal_weight").value))
        self.check_policy = policy.copy()
        self._init_drift(policy)
        self.params_pub = self.create_publisher(PolicyParameters, "policy/parameters", convert.RELIABLE)
        self.create_subscription(UInt32, "policy/version", self.version_callback, convert.LATCHED)
        self.driver = ReachServer(self, policy.params, "ceps_check", start=lambda t: None,
                                  command=self.check_command, version=lambda: self.adapter.version + 1,
                                  goal_topic=False, action=False)
        self.queue: "queue.Queue[np.ndarray]" = queue.Queue()
        self._seen_goals: "collections.deque" = collections.deque(maxlen=64)
        if self.get_parameter("online").value:
            # /goal itself, and the policy node's relay of each /goal it drives (same message): a goal
            # arrives by whichever path delivers it first, once (see arm_sim.reach_server)
            self.create_subscription(PointStamped, "goal", self.goal_callback, convert.RELIABLE)
            self.create_subscription(PointStamped, "xcsf_policy/goal_accepted", self.goal_callback,
                                     convert.RELIABLE)
        self.busy = False
        self.policy_node_version = None
        self.action = ActionServer(self, Adapt, "ceps_tuner/adapt", execute_callback=self.execute_callback,
                                   goal_callback=self.adapt_goal_callback,
                                   cancel_callback=lambda _: CancelResponse.ACCEPT)
        self.create_timer(0.2, self.online_callback)
        self.create_subscription(EpisodeResult, "arm/episode_result", self.drift_callback,
                                 convert.RELIABLE)
        if self.resumed:
            self.create_timer(1.0, self.send_resumed_version)
        self.get_logger().info(f"ceps_tuner ready: {path} version {self.adapter.version}, online "
                               f"{self.get_parameter('online').value}")

    # ---- helpers ----
    def _init_drift(self, policy) -> None:
        """The changed-arm watch: its parameters, its monitor (the model: the policy's nominal
        arm, or the arm recorded for the version resumed from) and its generator."""
        from reach_cli.drift import DriftMonitor, DriftSettings, load_identified_arm
        self.declare_parameter("drift.enabled", True, ParameterDescriptor(
            description="adapt to a changed arm: episodes costing other than the model "
                        "predicts -> identify the arm from their bags, adapt on the identified "
                        "model, check, publish"))
        convert.declare_dataclass_parameters(self, DriftSettings, prefix="drift.")
        try:
            settings = convert.dataclass_from_parameters(self, DriftSettings, prefix="drift.")
        except ValueError as exc:
            raise SystemExit(f"ceps_tuner: cannot start: {exc}") from None
        self.drift = DriftMonitor(policy.params, settings)
        self.drift_rng = np.random.default_rng([int(self.get_parameter("seed").value), 1])
        #: one dict per adaptation to a changed arm (what the log says, for a test or a benchmark)
        self.drift_events: list[dict] = []
        try:
            change = load_identified_arm(self.get_parameter("save_dir").value,
                                         self.adapter.version)
        except ValueError as exc:
            self.get_logger().warning(f"the identified arm is not read: {exc}")
            change = None
        if change is not None:
            self.drift.adopt(change)
            self.get_logger().info(f"the arm of version {self.adapter.version}: "
                                   f"{change.describe()}")

    def check_command(self, state: dict) -> np.ndarray:
        return self.check_policy.command(state["q"], state["qd"], state["target"])

    def version_callback(self, msg: UInt32):
        self.policy_node_version = int(msg.data)
        self.adapter.observe_running_version(int(msg.data))

    def send_resumed_version(self):
        """Resumed from a saved version: send it (every weight) while the policy node runs an older one
        (saved, then the last tuner process ended before its publication reached the node); again each
        second until the node's /policy/version shows it (a message sent before the node's
        subscription matched this new publisher is lost)."""
        running = self.policy_node_version
        if not self.resumed or running is None or not self.params_pub.get_subscription_count():
            return
        if running >= self.adapter.version or self.busy:
            self.resumed = running < self.adapter.version
            return
        update = PolicyParameters()
        update.header.stamp = self.get_clock().now().to_msg()
        update.policy_version, update.base_version = self.adapter.version, running
        update.sparse, update.theta = False, self.adapter.policy.get_param_vector().tolist()
        update.source = f"resumed tuner (version {self.adapter.version})"
        self.params_pub.publish(update)
        self.get_logger().info(f"version {self.adapter.version} sent to the policy node (it runs {running})")

    async def _in_thread(self, fn, feedback=None):
        """Run fn() in a worker thread, awaiting it without blocking the executor."""
        box = {}
        th = threading.Thread(target=lambda: box.setdefault("out", _capture(fn)), daemon=True)
        th.start()
        while th.is_alive():
            await sleep_async(self, 0.05)
            if feedback is not None:
                feedback()
        out, exc = box["out"]
        if exc is not None:
            raise exc
        return out

    def _publish_version(self, version: int, old_theta: np.ndarray, source: str) -> None:
        """Publish the adapter's accepted version on /policy/parameters."""
        msg = PolicyParameters()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.policy_version = version
        base = self.adapter.update_base
        if base is not None:       # the node runs the weights this version was tuned from
            idx, values = self.adapter.sparse_update(old_theta)
            msg.base_version = base
            msg.sparse = True
            msg.indices = idx.tolist()
            msg.values = values.tolist()
        else:                      # it runs another version: every weight
            msg.base_version = self.policy_node_version or 0
            msg.sparse = False
            msg.theta = self.adapter.policy.get_param_vector().tolist()
        msg.source = source
        self.params_pub.publish(msg)

    async def _adapt(self, target, method, iterations, time_limit, goal_handle=None):
        """Propose -> check -> accept -> publish; returns a dict for the result."""
        target = np.asarray(target, dtype=float)
        fb_queue: "queue.Queue[tuple]" = queue.Queue()
        cancel = (lambda: goal_handle.is_cancel_requested) if goal_handle is not None else None

        def progress(it, best, mean, elapsed):
            fb_queue.put((it, best, mean, elapsed))

        def publish_feedback():
            while goal_handle is not None and not fb_queue.empty():
                it, best, mean, elapsed = fb_queue.get()
                fb = Adapt.Feedback()
                fb.iteration, fb.best_cost, fb.mean_cost, fb.elapsed = int(it), float(best), float(mean), float(elapsed)
                goal_handle.publish_feedback(fb)

        self.busy = True
        try:
            old_theta = self.adapter.policy.get_param_vector().copy()
            cand = await self._in_thread(lambda: self.adapter.propose(target, method, iterations, time_limit,
                                                                      progress=progress, cancel=cancel),
                                         publish_feedback)
            publish_feedback()
            out = {"cost_before": cand.cost_before, "cost_after": cand.cost_after, "cost_checked": math.nan,
                   "accepted": False, "version": self.adapter.version, "cancelled": cand.cancelled}
            if cand.cancelled:
                out["message"] = "cancelled"
                return out
            if not cand.improves:
                out["message"] = (f"rejected: no improvement on the model ({cand.cost_after:+.5f} >= "
                                  f"{cand.cost_before:+.5f})")
                return out
            checked = cand.cost_after
            if self.get_parameter("check_episode").value:
                start = time.monotonic()
                while not self.driver.arm_idle() and time.monotonic() - start < 10.0:
                    await sleep_async(self, 0.05)
                self.check_policy = self.adapter.policy.copy()
                self.check_policy.set_param_vector(cand.theta)
                result, message = await self.driver.run_episode(target, self.check_command, "ceps_check")
                checked = result.cost if result is not None else math.nan
                out["cost_checked"] = checked
            version, message = self.adapter.accept(cand, checked)
            out["message"] = message
            if version is not None:
                self._publish_version(version, old_theta,
                                      f"{method} target ({target[0]:.3f}, {target[1]:.3f})")
                out.update(accepted=True, version=version)
            self.get_logger().info(f"adapt ({target[0]:.3f}, {target[1]:.3f}): J {cand.cost_before:+.5f} -> "
                                   f"{cand.cost_after:+.5f} (checked {checked:+.5f}): {message}")
            return out
        finally:
            self.busy = False

    # ---- Adapt action ----
    def adapt_goal_callback(self, goal):
        reason = adapt_goal_problem(self.driver, goal)
        if reason:
            self.get_logger().warning(f"Adapt goal refused: {reason}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    async def execute_callback(self, goal_handle):
        g = goal_handle.request
        iterations = int(g.iterations)
        time_limit = float(g.time_limit)
        if iterations == 0 and time_limit <= 0:
            iterations = int(self.get_parameter("iterations").value)
        res = Adapt.Result()
        try:
            out = await self._adapt(convert.point_xy(g.target), g.method or "lceps", iterations, time_limit,
                                    goal_handle)
        except Exception as exc:  # noqa: BLE001 - reported to the client, the node keeps running
            res.success, res.message = False, f"{type(exc).__name__}: {exc}"
            goal_handle.abort()
            return res
        res.cost_before, res.cost_after = out["cost_before"], out["cost_after"]
        res.cost_checked, res.accepted = out["cost_checked"], out["accepted"]
        res.policy_version, res.message = int(out["version"]), out["message"]
        res.success = True
        if out.get("cancelled"):
            goal_handle.canceled()
        else:
            goal_handle.succeed()
        return res

    # ---- online mode ----
    def goal_callback(self, msg: PointStamped):
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.point.x, msg.point.y)
        if key in self._seen_goals:
            return                     # the same goal by the other path
        self._seen_goals.append(key)
        target, reason = self.driver.check_target((msg.point.x, msg.point.y))
        if target is None:
            self.get_logger().warning(f"/goal ({msg.point.x:.3f}, {msg.point.y:.3f}) not queued: {reason}")
            return
        self.queue.put(target)
        self.get_logger().info(f"/goal ({target[0]:.3f}, {target[1]:.3f}) queued for adaptation "
                               f"({self.queue.qsize()} waiting)")

    def online_callback(self):
        if self.busy or self.queue.empty() or not self.driver.arm_idle():
            return
        target = self.queue.get()
        self.busy = True
        self.executor.create_task(self._online(target))

    async def _online(self, target):
        try:
            await self._adapt(target, self.get_parameter("method").value,
                              int(self.get_parameter("iterations").value),
                              float(self.get_parameter("time_limit").value))
        except Exception as exc:  # noqa: BLE001 - one bad target must not stop the node
            self.get_logger().error(f"online adaptation failed: {type(exc).__name__}: {exc}")
        finally:
            self.busy = False


    # ---- a changed arm ----
    def drift_callback(self, msg: EpisodeResult):
        """Each episode's result against the model's prediction (reach_cli.drift.DriftMonitor)."""
        if self.busy or not self.get_parameter("drift.enabled").value:
            return
        streak = self.drift.observe(self.adapter.policy, episode_id=msg.episode_id,
                                    target=(msg.target.x, msg.target.y), cost=msg.cost,
                                    reached=msg.reached, controller=msg.controller,
                                    policy_version=msg.policy_version, outcome=msg.outcome,
                                    bag_path=msg.bag_path)
        if streak is None:
            return
        self.busy = True
        self.executor.create_task(self._changed_arm(streak))

    async def _check_episodes(self, theta: np.ndarray, targets: np.ndarray,
                              attempts: int = 3) -> list:
        """Real episodes of theta to each target through the simulator (EpisodeResult or None
        each); an episode another controller's goal pre-empted is run again, up to attempts
        times."""
        from reach_cli.drift import WHOLE_OUTCOMES
        self.check_policy = self.adapter.policy.copy()
        self.check_policy.set_param_vector(theta)
        out = []
        for target in targets:
            result = None
            for _ in range(attempts):
                start = time.monotonic()
                while not self.driver.arm_idle() and time.monotonic() - start < 10.0:
                    await sleep_async(self, 0.05)
                result, _message = await self.driver.run_episode(
                    np.asarray(target, dtype=float), self.check_command, "ceps_check")
                if result is not None and result.outcome in WHOLE_OUTCOMES:
                    break
            out.append(result)
        return out

    async def _changed_arm(self, streak: list):
        """Identify -> search on the identified model -> check by real episodes -> accept and
        publish (reach_cli.drift)."""
        from arm_sim.identify import NotIdentifiable
        from reach_cli import drift
        log = self.get_logger()
        settings = self.drift.settings
        save_dir = self.get_parameter("save_dir").value
        t0 = time.monotonic()
        excess = np.array([o.excess for o in streak])
        event = {"episodes": [o.episode_id for o in streak], "excess": excess.tolist(),
                 "identified": None, "accepted": False, "version": None, "candidates": [],
                 "message": ""}
        self.drift_events.append(event)
        log.info(f"changed arm: {len(streak)} episodes in a row cost other than the model "
                 f"predicts (real - predicted J {excess.min():+.5f} .. {excess.max():+.5f}, "
                 f"tolerance {settings.tolerance:g}): identifying the arm from their bags")
        self.busy = True
        try:
            policy = self.adapter.policy
            check = drift.check_observations(streak, settings)
            data = await self._in_thread(lambda: drift.episodes_of(streak))
            phi_start = None
            for attempt in range(settings.max_candidates):
                def progress(r):
                    log.info(f"changed arm: search iteration {r.iteration + 1}/"
                             f"{settings.iterations}: best {r.best_cost:+.5f}, mean "
                             f"{r.mean_cost:+.5f} ({r.episodes} virtual episodes, "
                             f"{r.elapsed:.1f} s)")
                cand = await self._in_thread(lambda: drift.propose(
                    policy, self.drift, data, check, self.drift_rng, settings, phi_start,
                    progress))
                ident = cand.identification
                event["identified"] = ident.change.to_dict()
                log.info(f"changed arm: identified {ident.change.describe()} from "
                         f"{ident.episodes} episodes (largest std error "
                         f"{ident.std_error.max():.2g}); search from {cand.start}: model cost "
                         f"{cand.model_cost:+.5f}, {cand.virtual_episodes} virtual episodes in "
                         f"{cand.elapsed:.1f} s")
                results = await self._check_episodes(cand.theta, cand.check_targets)
                ran = [r is not None and r.outcome in drift.WHOLE_OUTCOMES for r in results]
                whole = [r for r, w in zip(results, ran) if w]
                costs = [r.cost if w else math.nan for r, w in zip(results, ran)]
                reached = [bool(r is not None and r.reached) for r in results]
                ok, why = drift.judge(cand, costs, reached, settings.min_success)
                event["candidates"].append({
                    "identified": ident.change.to_dict(), "start": cand.start,
                    "predicted": cand.predicted_costs.tolist(), "real": costs,
                    "before": cand.before_costs.tolist(), "accepted": ok, "why": why,
                    "virtual_episodes": cand.virtual_episodes})
                if ok:
                    old_theta = policy.get_param_vector().copy()
                    version, message = self.adapter.accept(
                        Candidate(target=cand.check_targets, method="changed-arm",
                                  theta=cand.theta, base_version=cand.base_version,
                                  cost_before=cand.cost_before, cost_after=cand.predicted_cost,
                                  iterations=len(cand.search), elapsed=cand.elapsed),
                        float(np.mean(costs)))
                    if version is not None:
                        self._publish_version(version, old_theta,
                                              f"changed arm ({ident.change.describe()})")
                        self.drift.adopt(ident.change)
                        drift.save_identified_arm(save_dir, version, ident.change, ident)
                        event.update(accepted=True, version=version, message=message)
                        log.info(f"changed arm: {why}; {message}, {time.monotonic() - t0:.1f} s "
                                 f"after the mismatch was noticed")
                        return
                    why = message
                log.info(f"changed arm: candidate {attempt + 1} rejected: {why}")
                # The check episodes ran on the same arm: identify from them too, search again
                # from the candidate.
                try:
                    data = data + await self._in_thread(lambda: drift.episodes_of(
                        [_Recorded(r.episode_id, r.bag_path) for r in whole]))
                except NotIdentifiable as exc:
                    log.warning(f"changed arm: the check episodes are not used: {exc}")
                phi_start = cand.phi
            event["message"] = f"no candidate passed its check ({settings.max_candidates} tried)"
            log.warning(f"changed arm: {event['message']}")
        except NotIdentifiable as exc:
            event["message"] = f"not identified: {exc}"
            log.warning(f"changed arm: {event['message']}")
        except Exception as exc:  # noqa: BLE001 - a failed adaptation must not stop the node
            event["message"] = f"{type(exc).__name__}: {exc}"
            log.error(f"changed arm: adaptation failed: {event['message']}")
        finally:
            event["elapsed"] = time.monotonic() - t0
            self.drift.reset()
            self.busy = False


class _Recorded:
    """An episode's id and bag (what reach_cli.drift.episodes_of reads)."""

    def __init__(self, episode_id, bag_path):
        self.episode_id, self.bag_path = int(episode_id), str(bag_path)


#: Largest Adapt budget a goal may ask for: iterations, and seconds of tuning.
MAX_ADAPT_ITERATIONS = 100_000
MAX_ADAPT_SECONDS = 24 * 3600.0


def adapt_goal_problem(driver, goal) -> str:
    """Why an Adapt goal is refused ("" if it is accepted): its target, method or budget."""
    target, reason = driver.check_target(convert.point_xy(goal.target))
    if target is None:
        return reason
    method = goal.method or "lceps"
    if method not in METHODS:
        return f"unknown method {method[:60]!r} (one of {', '.join(METHODS)})"
    if not 0 <= goal.iterations <= MAX_ADAPT_ITERATIONS:
        return f"iterations {goal.iterations} outside [0, {MAX_ADAPT_ITERATIONS}] (0: the node's default)"
    if not (math.isfinite(goal.time_limit) and 0.0 <= goal.time_limit <= MAX_ADAPT_SECONDS):
        return f"time_limit {goal.time_limit} s outside [0, {MAX_ADAPT_SECONDS:g}] (0: none)"
    return ""


def _capture(fn):
    try:
        return fn(), None
    except BaseException as exc:  # noqa: BLE001 - re-raised in the awaiting coroutine
        return None, exc


def main(args=None):
    convert.run_node(CEPSTunerNode, args=args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
