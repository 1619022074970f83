"""``calibrated``: ask the cloud when a calibrated estimate of its saving exceeds its cost.

What a careful engineer would build from the training traces, with two numbers tuned on
validation traces and nothing else hand-set:

* **Error models**, fitted on the train split only: four logistic regressions (scikit-learn)
  that give, from what the observation shows at a decision (the bank's ``feat_*`` columns, and of
  each cache whether it is filled, its confidence, its distance to the current input, its age, and
  whether the two caches agree), the probability that each answer the robot could output now is
  wrong: the robot cache's, the cloud cache's, a fresh robot answer's and a fresh cloud answer's.
  Their training rows are drawn from the train bank: a step ``t`` and, for each cache, the step it
  was answered at (log-uniform lags, so recent answers dominate as they do in play) or none; the
  labels are whether that answer differs from the label at ``t``. Reading the bank's labels is
  fitting, as a learner reads its rewards; at decision time the policy reads the observation and
  the action mask only.
* **Expected loss** of an output: ``alpha * ((1 - p) l_right + p l_wrong)`` with the env's loss
  (zero-one: ``alpha * p``; cross-entropy: the loss of a right or wrong answer at the cache's
  confidence, or its train-split mean for a fresh answer); an empty cache scores its own loss.
* **Value of a fresh cloud answer**: it helps at this step if it arrives at once, and at each
  later step ``k`` if it has arrived by then (the link's delay law, from the link's plans of
  train episodes) and the label has not changed since (``q^k``, ``q`` the train split's chance
  that the label stays from one step to the next), saving the gap between the best other answer
  and the cloud's at each such step.
* **Decision**: ask the cloud (3) when that saving exceeds ``cost_multiplier * beta * cost(3)``
  and the queries used are not ahead of the even pace ``(t + 1) N_budget / T`` by more than
  ``pace_slack``; otherwise take the cheapest of reusing a cache (its expected loss) and querying
  the robot (its expected loss plus ``beta * cost(2)``). In the staged protocol the same rule runs
  at each decision of a step: when the cloud is worth asking and a robot answer is the best
  fallback, the robot is asked first and the cloud decision is taken again with its confidence.

``cost_multiplier`` and ``pace_slack`` are swept together on validation traces (one batched env,
every candidate on the same episodes) unless given; what the sweep chose, every candidate's
validation return and the fit's figures are kept on the policy as ``tuning`` (run.json has them).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression

from offbench.baselines.heuristics import (
    QUERY_CLOUD,
    QUERY_ROBOT,
    REUSE_CLOUD,
    REUSE_ROBOT,
    HeuristicPolicy,
    sweep_on_validation,
)
from offbench.contract import AlgoEntry, BuildContext
from offbench.envs.links.interface import LOST
from offbench.envs.rewards import NO_PREDICTION
from offbench.options import Option

__all__ = ["ErrorModels", "CalibratedPolicy", "fit_error_models", "CALIBRATED", "MULTIPLIERS", "SLACKS"]

#: The answers whose error the models estimate, in this order.
TARGETS = ("robot_cache", "cloud_cache", "robot_fresh", "cloud_fresh")
#: The sweep's candidates: cost multipliers and pace slacks (queries ahead of the even pace).
MULTIPLIERS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 16.0)
SLACKS = (1.0, 2.0, 4.0, 16.0)
#: Training rows drawn from the train bank (fewer if the bank has fewer steps).
FIT_ROWS = 100_000
#: Train traces the policy plays (at every training budget fraction) for the second fit.
VISIT_TRACES = 400
#: The fit's own seed: the policy is a function of the data, the same on every cell seed.
FIT_SEED = 0
_EMPTY = 0.1  # chance that a drawn cache is empty


# ----------------------------------------------------------------------------- features
def _features(get: Any, feat_names: tuple[str, ...], has_dist: bool, horizon: int, num_classes: int) -> torch.Tensor:
    """The models' inputs from observation entries ``get(name) -> [...]`` (raw, not standardised)."""
    cols = [get(name) for name in feat_names]
    labels = []
    for who in ("robot", "cloud"):
        label = get(f"{who}_label")
        filled = (label > 0).to(torch.float32)
        conf = get(f"{who}_conf") * filled
        steps = get(f"{who}_age") * horizon * filled
        cols += [filled, conf, conf * conf, torch.log1p(steps), (steps < 0.5).to(torch.float32) * filled]
        if has_dist:
            dist = get(f"{who}_dist") * filled
            root = dist.clamp_min(0.0).sqrt()
            cols += [dist, root, conf * root]
        labels.append((label, filled))
    (r_label, r_filled), (c_label, c_filled) = labels
    agree = (r_label - c_label).abs() < 0.5 / num_classes
    cols.append(agree.to(torch.float32) * r_filled * c_filled)
    return torch.stack(cols, dim=-1)


def _training_rows(bank: Any, horizon: int, rows: int, seed: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Observation entries of drawn (step, cache) situations and whether each answer is wrong."""
    gen = torch.Generator().manual_seed(seed)
    n_steps = bank.num_traces * horizon
    if n_steps <= rows:
        flat = torch.arange(n_steps)
    else:
        flat = torch.randperm(n_steps, generator=gen)[:rows]
    trace, t = flat // horizon, flat % horizon
    label = bank.label[trace, t]
    k = float(bank.num_classes)
    obs = {name: bank.features[trace, t, i] for i, name in enumerate(bank.feature_names)}
    wrong = {}
    dist = bank.pairwise_distance() if bank.embedding is not None else None
    for who, pred, conf in (("robot", bank.robot_pred, bank.robot_conf), ("cloud", bank.cloud_pred, bank.cloud_conf)):
        # Log-uniform lag in 0..t: recent answers are the ones a policy reuses most.
        u = torch.rand(t.shape, generator=gen, dtype=torch.float64)
        lag = (torch.floor((t.to(torch.float64) + 1.0) ** u) - 1.0).to(torch.int64).clamp(0, None)
        lag = torch.minimum(lag, t)
        tau = t - lag
        filled = torch.rand(t.shape, generator=gen) >= _EMPTY
        cached = torch.where(filled, pred[trace, tau], NO_PREDICTION)
        obs[f"{who}_label"] = torch.where(filled, (cached + 1).to(torch.float32) / k, 0.0)
        obs[f"{who}_conf"] = torch.where(filled, conf[trace, tau], 0.0)
        obs[f"{who}_age"] = torch.where(filled, lag.to(torch.float32) / horizon, 1.0)
        if dist is not None:
            obs[f"{who}_dist"] = torch.where(filled, dist[trace, t, tau], 1.0)
        wrong[f"{who}_cache"] = cached != label
        wrong[f"{who}_fresh"] = pred[trace, t] != label
    return obs, wrong


class ErrorModels:
    """Four logistic regressions: P(answer wrong | observation) for each answer in :data:`TARGETS`.

    Attributes:
        mean, scale: the standardisation of the features (train split).
        weights: ``[4, F]`` coefficients; ``bias``: ``[4]`` intercepts.
        base_rates: each target's error rate on the training rows.
    """

    def __init__(self, feat_names, has_dist, horizon, num_classes, mean, scale, weights, bias, base_rates, rows):
        self.feat_names, self.has_dist = tuple(feat_names), bool(has_dist)
        self.horizon, self.num_classes = int(horizon), int(num_classes)
        self.mean, self.scale, self.weights, self.bias = mean, scale, weights, bias
        self.base_rates, self.rows = dict(base_rates), int(rows)

    def features(self, get: Any) -> torch.Tensor:
        """Standardised features of observation entries ``get(name)``."""
        raw = _features(get, self.feat_names, self.has_dist, self.horizon, self.num_classes)
        return (raw - self.mean) / self.scale

    def probabilities(self, get: Any) -> torch.Tensor:
        """``[..., 4]`` P(wrong) of the robot cache, the cloud cache, a fresh robot and a fresh cloud answer."""
        return torch.sigmoid(self.features(get) @ self.weights.T + self.bias)


def fit_error_models(
    bank: Any,
    *,
    rows: int = FIT_ROWS,
    seed: int = FIT_SEED,
    visited: tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]] | None = None,
) -> ErrorModels:
    """Fit the error models on a (train) bank.

    Args:
        bank: the trace bank to fit on (the train split's).
        rows: how many (step, cache) situations to draw.
        seed: the draw's seed.
        visited: observation entries and wrong answers of situations a policy met on the same
            bank (:func:`visited_rows`), fitted on together with the drawn ones.

    Returns:
        The fitted :class:`ErrorModels`.
    """
    horizon = bank.horizon
    obs, wrong = _training_rows(bank, horizon, rows, seed)
    if visited is not None:
        obs = {name: torch.cat([obs[name], visited[0][name]]) for name in obs}
        wrong = {name: torch.cat([wrong[name], visited[1][name]]) for name in wrong}
    has_dist = bank.embedding is not None
    raw = _features(obs.__getitem__, tuple(bank.feature_names), has_dist, horizon, bank.num_classes)
    mean = raw.mean(0)
    scale = raw.std(0).clamp_min(1e-6)
    x = ((raw - mean) / scale).double().numpy()
    weights, bias, base = [], [], {}
    for target in TARGETS:
        y = wrong[target].numpy()
        base[target] = float(y.mean())
        if y.min() == y.max():
            # One class only (a cloud that is never wrong): the model is that constant.
            weights.append(np.zeros(x.shape[1]))
            bias.append(30.0 if y[0] else -30.0)
            continue
        model = LogisticRegression(C=1.0, max_iter=2000).fit(x, y)
        weights.append(model.coef_[0])
        bias.append(float(model.intercept_[0]))
    return ErrorModels(
        bank.feature_names, has_dist, horizon, bank.num_classes, mean, scale,
        torch.tensor(np.stack(weights), dtype=torch.float32), torch.tensor(bias, dtype=torch.float32),
        base, wrong["robot_cache"].numel(),
    )


def visited_rows(env: Any, policy: Any, rows: torch.Tensor, budgets: torch.Tensor) -> tuple[dict, dict]:
    """Play ``rows`` (with ``budgets``) on ``env`` and label every decision's situation.

    A fit's data, like a learner's rewards: the labels come from the env's bank and its
    accounting (which step each decision was taken at), never from what the policy reads.

    Returns:
        ``(observation entries, wrong answers)`` as :func:`_training_rows` gives them.
    """
    env.set_schedule(rows, budgets)
    steps = env.horizon * (3 if env.staged else 1)
    rollout = env.rollout(steps, policy, break_when_any_done=False, auto_reset=True)
    info = rollout["next", "info"]
    keep = info["episode"] >= 0
    obs = rollout["observation"][keep]
    row = rows[info["episode"][keep]]
    t = info["t"][keep]
    bank, names, k = env.bank, env.observation_names, env.bank.num_classes
    entries = {name: obs[:, i] for i, name in enumerate(names)}
    label = bank.label[row, t]
    wrong = {}
    for who, pred in (("robot", bank.robot_pred), ("cloud", bank.cloud_pred)):
        cached = torch.round(entries[f"{who}_label"] * k).long() - 1
        wrong[f"{who}_cache"] = cached != label
        wrong[f"{who}_fresh"] = pred[row, t] != label
    return entries, wrong


# ----------------------------------------------------------------------------- link and labels
def label_persistence(bank: Any) -> float:
    """The chance that the label of the next step is the current one (train split)."""
    if bank.horizon < 2:
        return 0.0
    return float((bank.label[:, 1:] == bank.label[:, :-1]).to(torch.float64).mean())


def delay_law(env: Any, *, seed: int = FIT_SEED) -> torch.Tensor:
    """``[T]``: P(a request's answer is in the cloud cache ``k`` steps after it was sent), k = 0..T-1.

    From the link's plans of the env's episodes (one per trace, keys drawn as a training reset
    does), every step counted as a send step; a lost answer never arrives.
    """
    horizon = env.horizon
    if env.link.instant:
        return torch.ones(horizon, dtype=torch.float64)
    bank = env.bank
    keys = torch.randint(1 << 62, (bank.num_traces,), generator=torch.Generator().manual_seed(seed))
    if bank.payload_bytes is not None:
        payload = bank.payload_bytes.to(torch.float64)
    else:
        payload = torch.full((bank.num_traces, horizon), float(env.describe()["payload_bytes"]), dtype=torch.float64)
    arrival = env.link.plan(keys, payload).arrival
    delay = arrival - torch.arange(horizon)
    delay = torch.where(arrival == LOST, horizon, delay).reshape(-1)
    counts = torch.bincount(delay.clamp(0, horizon), minlength=horizon + 1)[:horizon].to(torch.float64)
    return counts.cumsum(0) / delay.numel()


def future_weights(arrived: torch.Tensor, persistence: float) -> torch.Tensor:
    """``[T + 1]``: at ``h`` steps left, the expected later steps at which a fresh cloud answer
    is in the cache and still right: ``sum_{k=1}^{h-1} P(arrived by k) q^k``."""
    horizon = arrived.numel()
    k = torch.arange(horizon, dtype=torch.float64)
    terms = torch.where(k >= 1, arrived * persistence**k, 0.0)
    return torch.cat([torch.zeros(1, dtype=torch.float64), terms.cumsum(0)]).to(torch.float32)


# ----------------------------------------------------------------------------- the policy
class CalibratedPolicy(HeuristicPolicy):
    """Ask the cloud when its estimated saving exceeds ``cost_multiplier`` times its cost.

    Args:
        env: the env it acts in (names, horizon, protocol, reward, classes).
        models: the fitted :class:`ErrorModels`.
        arrived: ``[T]`` P(answer in the cache ``k`` steps after the request) (:func:`delay_law`).
        persistence: P(the label stays from one step to the next) (:func:`label_persistence`).
        fresh_losses: ``{"robot": (l_right, l_wrong), "cloud": ...}`` mean losses of a fresh answer.
        cost_multiplier: ask when the saving exceeds this times ``beta * cost(3)`` (or one value
            per env slot, for sweeps).
        pace_slack: queries the policy may be ahead of the even pace (or one per slot).
    """

    def __init__(self, env, models, arrived, persistence, fresh_losses, cost_multiplier=1.0, pace_slack=2.0) -> None:
        super().__init__(env)
        if tuple(models.feat_names) != tuple(env.bank.feature_names) or models.horizon != self.horizon:
            raise ValueError("the error models were fitted on a bank with other features or another horizon")
        self.models = models
        self.has_dist = models.has_dist and "robot_dist" in self.names
        reward = env.reward_model
        self.alpha = float(reward.alpha)
        self.penalty = [float(p) for p in reward.action_penalty()]
        loss_fn, k = reward.loss_fn(), env.bank.num_classes
        self._loss_fn, self._k = loss_fn, k
        zero = torch.zeros(1, dtype=torch.int64)
        self.empty_loss = float(loss_fn(zero + NO_PREDICTION, torch.zeros(1), zero, k))
        self.fresh_losses = {who: tuple(float(v) for v in pair) for who, pair in fresh_losses.items()}
        self.p_now = float(arrived[0])
        self.weights = future_weights(arrived.to(torch.float64), float(persistence))
        self.cost_multiplier = cost_multiplier
        self.pace_slack = pace_slack

    def _cache_loss(self, p: torch.Tensor, conf: torch.Tensor, filled: torch.Tensor) -> torch.Tensor:
        """Expected weighted loss of reusing a cache with P(wrong) ``p`` and confidence ``conf``."""
        pred = torch.zeros(conf.shape, dtype=torch.int64)
        right = self._loss_fn(pred, conf, pred, self._k)
        wrong = self._loss_fn(pred, conf, pred + 1, self._k) if self._k > 1 else right
        expected = (1.0 - p) * right + p * wrong
        return self.alpha * torch.where(filled, expected, self.empty_loss)

    def _fresh_loss(self, p: torch.Tensor, who: str) -> torch.Tensor:
        right, wrong = self.fresh_losses[who]
        return self.alpha * ((1.0 - p) * right + p * wrong)

    def act(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        p = self.models.probabilities(lambda name: self.col(obs, name))
        inf = torch.full(obs.shape[:-1], math.inf)
        l_rc = self._cache_loss(p[..., 0], self.col(obs, "robot_conf"), self.col(obs, "robot_label") > 0)
        l_cc = self._cache_loss(p[..., 1], self.col(obs, "cloud_conf"), self.col(obs, "cloud_label") > 0)
        l_rf = self._fresh_loss(p[..., 2], "robot")
        l_cf = self._fresh_loss(p[..., 3], "cloud")
        # What each non-cloud action costs now (loss and action cost), inf where masked.
        options = torch.stack([
            torch.where(mask[..., REUSE_ROBOT], l_rc + self.penalty[REUSE_ROBOT], inf),
            torch.where(mask[..., REUSE_CLOUD], l_cc + self.penalty[REUSE_CLOUD], inf),
            torch.where(mask[..., QUERY_ROBOT], l_rf + self.penalty[QUERY_ROBOT], inf),
        ], dim=-1)
        best_value, best = options.min(-1)
        # Without a cloud answer now: the staged step still ends on the best other output; the
        # paper step outputs the cloud cache as it stands (or nothing).
        if self.staged:
            waiting = best_value
        else:
            waiting = torch.where(mask[..., REUSE_CLOUD], l_cc, self.alpha * self.empty_loss)
        now = best_value - (self.p_now * l_cf + (1.0 - self.p_now) * waiting)
        # Later steps: the best answer without asking (losses only) against the fresh cloud's.
        held = torch.stack([
            torch.where(mask[..., REUSE_ROBOT], l_rc, inf),
            torch.where(mask[..., REUSE_CLOUD], l_cc, inf),
            l_rf,
        ], dim=-1).min(-1).values
        t, budget, used = self.counts(obs)
        steps_left = (self.horizon - t).clamp(0, self.horizon).long()
        saving = now + (held - l_cf).clamp_min(0.0) * self.weights[steps_left]
        multiplier = torch.as_tensor(self.cost_multiplier, dtype=obs.dtype).expand(t.shape)
        slack = torch.as_tensor(self.pace_slack, dtype=obs.dtype).expand(t.shape)
        on_pace = used * self.horizon < (t + 1) * budget + slack * self.horizon
        ask = mask[..., QUERY_CLOUD] & on_pace & (saving > multiplier * self.penalty[QUERY_CLOUD])
        action = best
        if self.staged:
            # The robot's answer is the fallback anyway: ask it first, decide on the cloud with
            # its confidence at the next decision of this step.
            robot_first = best == QUERY_ROBOT
            return torch.where(ask & ~robot_first, QUERY_CLOUD, action)
        return torch.where(ask, QUERY_CLOUD, action)


# ----------------------------------------------------------------------------- building
def fresh_mean_losses(bank: Any, loss_fn: Any) -> dict[str, tuple[float, float]]:
    """Mean loss of a right and of a wrong fresh answer of each model on a (train) bank."""
    out = {}
    for who, pred, conf in (("robot", bank.robot_pred, bank.robot_conf), ("cloud", bank.cloud_pred, bank.cloud_conf)):
        loss = loss_fn(pred, conf, bank.label, bank.num_classes)
        right = pred == bank.label
        mean_right = float(loss[right].mean()) if bool(right.any()) else 0.0
        mean_wrong = float(loss[~right].mean()) if bool((~right).any()) else mean_right
        out[who] = (mean_right, mean_wrong)
    return out


def _candidates(config: dict[str, Any]) -> list[tuple[float, float]]:
    multipliers = MULTIPLIERS if config.get("cost_multiplier") is None else (float(config["cost_multiplier"]),)
    slacks = SLACKS if config.get("pace_slack") is None else (float(config["pace_slack"]),)
    return list(itertools.product(multipliers, slacks))


def _build(ctx: BuildContext) -> CalibratedPolicy:
    # The train envs take the fit's own seed, not the cell's: the policy is a function of the
    # data, the same on every seed (its entry is seed_invariant).
    train = ctx.make_env(split="train", num_envs=1, seed=FIT_SEED)
    arrived = delay_law(train)
    persistence = label_persistence(train.bank)
    fresh = fresh_mean_losses(train.bank, train.reward_model.loss_fn())
    models = fit_error_models(train.bank)
    # Fit again with the situations the policy meets on train episodes (every candidate
    # multiplier in turn over the slots), where a first fit on drawn caches is least sure.
    traces = torch.arange(min(train.bank.num_traces, VISIT_TRACES))
    budgets = torch.tensor([round(f * train.horizon) for f in train.budget_fracs])
    rows, budgets = traces.repeat_interleave(budgets.numel()), budgets.repeat(traces.numel())
    player = ctx.make_env(split="train", num_envs=rows.numel(), seed=FIT_SEED)
    spread = torch.tensor(MULTIPLIERS, dtype=torch.float32).repeat(-(-rows.numel() // len(MULTIPLIERS)))
    scout = CalibratedPolicy(player, models, arrived, persistence, fresh, spread[: rows.numel()], max(SLACKS))
    models = fit_error_models(train.bank, visited=visited_rows(player, scout, rows, budgets))
    fit = {
        "rows": models.rows,
        "error_rates": {k: round(v, 4) for k, v in models.base_rates.items()},
        "label_persistence": round(persistence, 4),
        "answer_now": round(float(arrived[0]), 4),
        "answer_within_5_steps": round(float(arrived[min(5, arrived.numel() - 1)]), 4),
    }

    def make(env: Any, multiplier: Any, slack: Any) -> CalibratedPolicy:
        return CalibratedPolicy(env, models, arrived, persistence, fresh, multiplier, slack)

    candidates = _candidates(ctx.config)
    if len(candidates) == 1:
        policy = make(ctx.env, *candidates[0])
        policy.tuning = {"parameters": dict(zip(("cost_multiplier", "pace_slack"), candidates[0])), "fit": fit}
        return policy
    table = torch.tensor(candidates, dtype=torch.float32)

    def make_slotted(env: Any, index: torch.Tensor) -> CalibratedPolicy:
        chosen = table[index.long()]
        return make(env, chosen[:, 0], chosen[:, 1])

    best, scores = sweep_on_validation(ctx, make_slotted, list(range(len(candidates))))
    multiplier, slack = candidates[int(best)]
    policy = make(ctx.env, multiplier, slack)
    policy.tuning = {
        "parameters": {"cost_multiplier": multiplier, "pace_slack": slack},
        "validation_returns": {
            f"cost_multiplier={m:g},pace_slack={s:g}": scores[float(i)] for i, (m, s) in enumerate(candidates)
        },
        "fit": fit,
    }
    return policy


CALIBRATED = AlgoEntry(
    id="calibrated",
    description=(
        "ask the cloud when a calibrated estimate of its saving (error models fitted on train, the "
        "link's delay) exceeds its cost; cost multiplier and pace swept on validation"
    ),
    build=_build,
    defaults={"cost_multiplier": None, "pace_slack": None},
    options={
        "cost_multiplier": Option(
            "float", doc="ask when the saving exceeds this times the cloud's cost (no sweep)", low=0.0, nullable=True,
        ),
        "pace_slack": Option(
            "float", doc="cloud queries allowed ahead of the even pace (no sweep)", low=0.0, nullable=True,
        ),
    },
    splits=("train", "val"),
    sweep_size=lambda config: 0 if len(_candidates(config)) == 1 else len(_candidates(config)),
    seed_invariant=True,
)
