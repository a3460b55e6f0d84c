"""DAgger warm start of the teacher from the scripted privileged expert, before PPO fine-tunes it.

The paper trains its teacher with PPO alone for 4.8e8 high-level steps on a GPU; this project's CPU budget is
about 10^6 per day. The honest shortcut the teacher issue names: clone the scripted expert
(:class:`~dqwarp.policies.scripted.ScriptedExpert`, the oracle row) into the teacher's actor with DAgger (Ross et
al. 2011), then let PPO improve on it. The expert only labels; the benchmark rules and rewards are unchanged.

Rounds ``r = 0 .. rounds - 1``: for ``steps`` high-level steps the worlds act with the expert's action where a
per-world, per-step coin with probability ``beta_r`` says so, else with the actor's mean action; every visited
observation is stored with the expert's action as its label (DAgger's aggregated data set); then the actor's mean is
fitted to all labels so far. ``beta_0 = 1`` (the expert drives: behaviour cloning), then ``beta_r = beta_decay ** r``,
and the last round is driven by the actor alone (``beta = 0``), so that its success rate measures the clone.

The labels are the expert's actions as the task applies them (:func:`applied_actions`: the EE increments and base
commands clipped to the task's ranges, the gripper as +-1), and the loss is the mean squared error of each action
dimension divided by its range (:func:`action_scale`), so that a 0.05 m EE step weighs as much as a 0.45 m/s
command; with ``clip_aware`` an output beyond a clip the expert's action exceeds counts as right
(:func:`action_errors`). With a teacher of ``phase_heads`` the cross-entropy of its phase logits against the
expert's phase is added (``phase_weight``) and the action loss fits the output of the expert's phase. With a GFM
teacher, the cross-entropy of the GFM's attention against the grasp the expert aims at (its chosen grasp, or on the
way the one it turns toward) is added with weight ``attention_weight``: the fused grasp the MLP head reads is then
the expert's grasp rather than an average of candidates (a mean-squared fit of the actions alone averaged the
expert's grasp-dependent steps near the object into a stall, ``docs/log/teacher.md``).
After the rounds the actor's standard deviation is set per dimension to ``std_fraction`` of that range
(PPO's exploration: one scalar std for every dimension would be as wide on a 5 cm EE step as on a 0.45 m/s command).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict

from dqwarp.policies.scripted import ExpertConfig

__all__ = [
    "DaggerConfig",
    "DaggerPPO",
    "action_errors",
    "action_scale",
    "applied_actions",
    "dagger_loss",
    "dagger_warm_start",
    "phase_class_weights",
    "set_action_std",
]


@dataclass(frozen=True, kw_only=True)
class DaggerConfig:
    """Settings of the DAgger warm start (:func:`dagger_warm_start`).

    Attributes:
        rounds: data-collection rounds (at least 1).
        steps: high-level steps per world per round.
        beta_decay: the expert's share in round ``r >= 1`` is ``beta_decay ** r``; the last round has none.
        epochs: passes over the aggregated data after each round.
        batch_size: samples per gradient step.
        learning_rate: Adam's rate for the actor.
        std_fraction: the actor's std per dimension afterwards, as a fraction of the dimension's range.
        attention_weight: weight of the GFM attention's cross-entropy against the grasp the expert aims at
            (``ScriptedExpert.target_grasp``), added to the action loss where the expert aims at one; 0 (and any
            teacher without GFM) fits the actions alone.
        phase_balance: weight each phase's cross-entropy by the inverse of its share of the aggregated samples
            (so that every phase weighs alike): the close phase is about 5 % of the samples, and a clone that
            misses its onset lifts with open jaws.
        lr_decay: the learning rate of round ``r`` is ``learning_rate * lr_decay ** r``: the later rounds, whose
            data set holds the earlier ones, refine rather than refit (Adam's steps at a fixed rate limit how
            closely the small EE steps near a grasp are fitted).
        clip_aware: compare with the expert's action as the task applies it only where the clip matters: in a
            dimension the expert's action exceeds the task's clip, any output beyond the same clip is right (a
            one-sided loss, :func:`action_errors`); inside it, the squared error as before. The actor may then
            output the expert's unclipped EE step, a linear function of the aimed grasp's offset from the goal,
            rather than fit the clip's kink (60 % of the pre-grasp labels have an axis at it).
        ppo_epochs: with more than 0, PPO goes on fitting the DAgger loss (:class:`DaggerPPO`): after each PPO
            update, this many passes over the rollout's states (which the PPO policy visited) labelled by the
            expert, with the loss above; 0 (the default): PPO alone.
        ppo_mini_batches: mini-batches per pass of that fit.
        ppo_learning_rate: Adam's rate of that fit (its own optimiser: PPO's adaptive rate is unrelated).
        expert: the labelling expert's settings (by default the oracle's, whose grasp choice, re-chosen at every
            pre-grasp step with top-down grasps preferred, the teacher's observation determines and the GFM's
            attention can express: ``ExpertConfig.rechoose``, ``ExpertConfig.down_weight``); its ``rot_frame``
            and ``rot_clip`` are replaced by the task's.
    """

    rounds: int = 8
    steps: int = 100
    beta_decay: float = 0.5
    epochs: int = 10
    batch_size: int = 1024
    learning_rate: float = 1e-3
    std_fraction: float = 0.2
    attention_weight: float = 0.5
    phase_weight: float = 0.5
    phase_balance: bool = False
    clip_aware: bool = False
    lr_decay: float = 1.0
    ppo_epochs: int = 0
    ppo_mini_batches: int = 6
    ppo_learning_rate: float = 1e-4
    expert: ExpertConfig = ExpertConfig()

    def __post_init__(self):
        if self.rounds < 1 or self.steps < 1 or self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"rounds, steps, epochs and batch_size must be at least 1: {self}")
        if not 0.0 <= self.beta_decay <= 1.0 or not self.std_fraction > 0.0 or not self.learning_rate > 0.0:
            raise ValueError(f"beta_decay in [0, 1], std_fraction and learning_rate above 0: {self}")
        if not 0.0 < self.lr_decay <= 1.0:
            raise ValueError(f"lr_decay must lie in (0, 1]: {self}")
        if self.ppo_epochs < 0 or self.ppo_mini_batches < 1 or not self.ppo_learning_rate > 0.0:
            raise ValueError(f"ppo_epochs at least 0, ppo_mini_batches at least 1, ppo_learning_rate above 0: {self}")
        if self.attention_weight < 0.0 or self.phase_weight < 0.0:
            raise ValueError(f"attention_weight and phase_weight must be at least 0: {self}")

    def beta(self, r: int) -> float:
        """The expert's share of the actions in round ``r``."""
        if r == 0:
            return 1.0
        return 0.0 if r == self.rounds - 1 else self.beta_decay**r


def action_scale(task_cfg) -> torch.Tensor:
    """The range of each high-level action dimension (9,), from a :class:`~dqwarp.tasks.dqbench.BenchConfig`:
    EE position steps ``pos_clip`` [m] (3), EE rpy steps ``rot_clip`` [rad] (3), gripper 1 (its sign is the
    command), ``vx_max`` [m/s], ``yaw_max`` [rad/s]."""
    c = task_cfg
    return torch.tensor([c.pos_clip] * 3 + [c.rot_clip] * 3 + [1.0, c.vx_max, c.yaw_max])


def applied_actions(actions: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """The actions (N, 9) as the task applies them: each dimension clipped to +-its ``scale`` (9,), the gripper
    (dimension 6) as -1 (close, a negative action) or +1 (open)."""
    out = torch.maximum(torch.minimum(actions, scale), -scale)
    out[:, 6] = torch.where(actions[:, 6] < 0.0, -1.0, 1.0)
    return out


def action_errors(pred: torch.Tensor, raw: torch.Tensor, scale: torch.Tensor, clip_aware: bool) -> torch.Tensor:
    """The errors (N, 9) of predicted actions against the expert's ``raw`` actions, in units of each dimension's
    range ``scale`` (9,), that the DAgger loss squares.

    Without ``clip_aware``: ``(pred - applied_actions(raw)) / scale``. With it, where ``raw`` lies beyond
    ``+-scale`` (the task clips it) the error is how far ``pred`` falls short of that clip (0 beyond it), elsewhere
    as without; the gripper (dimension 6) is compared with its applied +-1 either way.
    """
    label = applied_actions(raw, scale)
    err = pred - label
    if clip_aware:
        hi = scale.expand_as(raw)
        short = torch.where(raw >= hi, torch.relu(hi - pred), torch.relu(pred + hi))
        err = torch.where(raw.abs() >= hi, short, err)
        err[:, 6] = pred[:, 6] - label[:, 6]
    return err / scale


def dagger_loss(actor, td: TensorDict, raw: torch.Tensor, scale: torch.Tensor, cfg: DaggerConfig, *,
                phase: torch.Tensor | None = None, phase_weights: torch.Tensor | None = None,
                aim: torch.Tensor | None = None):
    """The DAgger loss of ``actor`` on a batch: the mean squared :func:`action_errors` of its mean action against
    the expert's ``raw`` actions (B, 9), plus ``cfg.phase_weight`` times the cross-entropy of its phase logits
    against the expert's ``phase`` (B,) (with ``phase_heads``; the action is then the output of the expert's
    phase, weighted by ``phase_weights`` (num,) or not), plus ``cfg.attention_weight`` times the cross-entropy of
    the GFM's attention against the grasp ``aim`` (B,) the expert aims at (-1: none) where given.

    Returns:
        ``(loss, mse, err, logits, attention)``: the scalar loss with its gradient, the action term (detached), the
        errors (B, 9) (detached, in units of ``scale``), the phase logits (B, P) (detached; None without phase),
        and the detached attention (A, K) of the A samples with an aimed grasp (None without ``aim``).
    """
    from dqwarp.models.teacher import select_phase

    logits = att = None
    if phase is not None:
        outs, logits, att_all = actor.phase_outputs(td)
        pred = select_phase(outs, phase)
    elif aim is not None:
        pred, att_all = actor.mean_and_attention(td)
    else:
        pred = actor(td)
    err = action_errors(pred, raw, scale, cfg.clip_aware)
    mse = (err**2).mean()
    loss = mse
    if phase is not None:
        loss = loss + cfg.phase_weight * torch.nn.functional.cross_entropy(logits, phase, weight=phase_weights)
    if aim is not None:
        has = aim >= 0
        if bool(has.any()):
            a = att_all[has]
            ce = -torch.log(a.gather(1, aim[has, None]).clamp(min=1e-8)).mean()
            loss = loss + cfg.attention_weight * ce * has.float().mean()
            att = a.detach()
        else:
            att = att_all[:0].detach()
    return loss, mse.detach(), err.detach(), None if logits is None else logits.detach(), att


def phase_class_weights(phases: torch.Tensor, num: int) -> torch.Tensor:
    """Cross-entropy weights (num,) of the phase classes for the samples' ``phases`` (M,): each phase's inverse
    share of them, divided by ``num``, so that every phase present weighs alike in total; 0 for a phase absent."""
    counts = torch.bincount(phases, minlength=num).float()
    return torch.where(counts > 0, phases.shape[0] / (num * counts.clamp(min=1.0)), 0.0)


def set_action_std(actor, std: torch.Tensor) -> None:
    """Set a Gaussian actor's standard deviation per dimension (``std`` (9,)), for either of rsl-rl's
    parameterisations."""
    dist = actor.distribution
    with torch.no_grad():
        if dist.std_type == "log":
            dist.log_std_param.copy_(std.log())
        else:
            dist.std_param.copy_(std)


def dagger_warm_start(task, actor, cfg: DaggerConfig, *, expert=None, progress: bool = True, log=print) -> dict:
    """Fit ``actor`` (an rsl-rl model whose ``actor(obs)`` is its mean action) to the scripted expert by DAgger on
    ``task`` (a :class:`~dqwarp.tasks.dqbench.BenchTask`, whose worlds keep their objects). The worlds' episodes
    continue across rounds; the task is left wherever the last round ended.

    Args:
        task: The benchmark task the teacher trains on.
        actor: The teacher's actor (``GFMTeacher``), trained in place; its normalisers are updated from the data.
        cfg: Rounds, schedule of the expert's share, optimiser.
        expert: The labelling policy (default: a :class:`~dqwarp.policies.scripted.ScriptedExpert` over the task).
        progress: Show a progress bar.
        log: Where the per-round summary lines go.

    Returns:
        A summary: ``cfg``, per round ``beta``, ``samples`` (aggregated), ``episodes`` and ``successes`` finished in
        the round, ``loss`` (the last epoch's mean normalised MSE), per-dimension ``rmse`` of the last epoch in the
        actions' units, ``attention_ce`` and ``attention_match`` (the last epoch's cross-entropy and the share of
        samples whose largest attention weight is on the expert's grasp, over the samples with one; NaN without),
        ``phase_accuracy`` (with ``phase_heads``: the share of samples whose most likely phase is the expert's;
        NaN without),
        ``seconds``; and ``std`` (9,), the actor's std afterwards.
    """
    from tqdm import tqdm

    from dqwarp.policies.scripted import ScriptedExpert, expert_config_for

    scale = action_scale(task.cfg)
    if expert is None:
        expert = ScriptedExpert(task.num_envs, task.num_grasps, expert_config_for(task.cfg, cfg.expert))
    model_cfg = getattr(actor, "cfg", None)
    use_attention = cfg.attention_weight > 0.0 and bool(getattr(model_cfg, "use_gfm", False))
    phase_heads = int(getattr(model_cfg, "phase_heads", 0))
    obs = task.get_observations()
    groups = [g for g in actor.obs_groups if g != "object_feature"]
    features = obs["object_feature"].clone() if "object_feature" in actor.obs_groups else None
    n = task.num_envs
    data: dict[str, list[torch.Tensor]] = {g: [] for g in groups}
    worlds: list[torch.Tensor] = []
    labels: list[torch.Tensor] = []
    targets: list[torch.Tensor] = []
    phases: list[torch.Tensor] = []
    optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.learning_rate)
    gen = torch.Generator().manual_seed(int(task.cfg.seed))
    summary = {"cfg": asdict(cfg), "rounds": []}
    bar = tqdm(total=cfg.rounds * cfg.steps, desc="dagger", unit="step", disable=not progress)
    for r in range(cfg.rounds):
        t0 = time.time()
        beta = cfg.beta(r)
        episodes = successes = 0
        actor.eval()
        for _ in range(cfg.steps):
            with torch.inference_mode():
                raw = expert(obs)
                label = applied_actions(raw, scale)
                act = label
                if beta < 1.0:
                    own = actor(obs)
                    pick = torch.rand(n, generator=gen) < beta
                    act = torch.where(pick[:, None], label, own)
            for g in groups:
                data[g].append(obs[g].clone())
            worlds.append(torch.arange(n))
            labels.append(raw.clone())
            targets.append(getattr(expert, "target_grasp", torch.full((n,), -1)).clone())
            if phase_heads:
                phases.append(expert.phase.clamp(max=phase_heads - 1).clone())
            obs, _, dones, _ = task.step(act)
            expert.reset(dones)
            episodes += int(dones.sum())
            successes += int((task.last_episode[:, 0] > 0.5)[dones].sum())
            bar.update(1)
        # the new data updates the normalisers (once per round, as PPO does once per iteration; rsl-rl's
        # normalisers update only in training mode)
        actor.train()
        new = {g: torch.cat(data[g][-cfg.steps :]) for g in groups}
        new_w = torch.cat(worlds[-cfg.steps :])
        if features is not None:
            new["object_feature"] = features[new_w]
        actor.update_normalization(TensorDict(new, batch_size=[new_w.shape[0]]))
        full = {g: torch.cat(data[g]) for g in groups}
        full_w = torch.cat(worlds)
        y = torch.cat(labels)
        aim = torch.cat(targets)
        phase = torch.cat(phases) if phase_heads else None
        m = y.shape[0]
        phase_w = phase_class_weights(phase, phase_heads) if phase_heads and cfg.phase_balance else None
        for group in optimizer.param_groups:
            group["lr"] = cfg.learning_rate * cfg.lr_decay**r
        for _ in range(cfg.epochs):
            perm = torch.randperm(m, generator=gen)
            total, sq = 0.0, torch.zeros(y.shape[1])
            ce_sum, hits, aimed, phase_hits = 0.0, 0, 0, 0
            for i in range(0, m, cfg.batch_size):
                idx = perm[i : i + cfg.batch_size]
                batch = {g: full[g][idx] for g in groups}
                if features is not None:
                    batch["object_feature"] = features[full_w[idx]]
                td = TensorDict(batch, batch_size=[idx.shape[0]])
                ph = phase[idx] if phase_heads else None
                tg = aim[idx] if use_attention else None
                loss, mse, err, logits, att = dagger_loss(
                    actor, td, y[idx], scale, cfg, phase=ph, phase_weights=phase_w, aim=tg
                )
                if phase_heads:
                    phase_hits += int((logits.argmax(1) == ph).sum())
                if att is not None:
                    has = tg >= 0
                    ce_sum += float(-torch.log(att.gather(1, tg[has, None]).clamp(min=1e-8)).sum())
                    hits += int((att.argmax(1) == tg[has]).sum())
                    aimed += int(has.sum())
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
                optimizer.step()
                total += float(mse) * idx.shape[0]
                sq += ((err * scale) ** 2).sum(0)
        rnd = {
            "round": r,
            "beta": beta,
            "samples": m,
            "episodes": episodes,
            "successes": successes,
            "loss": total / m,
            "rmse": (sq / m).sqrt().tolist(),
            "attention_ce": ce_sum / aimed if aimed else math.nan,
            "attention_match": hits / aimed if aimed else math.nan,
            "phase_accuracy": phase_hits / m if phase_heads else math.nan,
            "seconds": time.time() - t0,
        }
        summary["rounds"].append(rnd)
        rate = f"{successes}/{episodes}" if episodes else "0/0"
        log(
            f"[dqwarp.train] dagger round {r + 1}/{cfg.rounds}: expert share {beta:.3f}, successes {rate}, "
            f"{m} samples, loss {rnd['loss']:.4f}, attention on the expert's grasp {rnd['attention_match']:.2f}, "
            f"phase accuracy {rnd['phase_accuracy']:.2f}, "
            f"{rnd['seconds']:.0f} s"
        )
    bar.close()
    actor.eval()
    std = cfg.std_fraction * scale
    set_action_std(actor, std)
    summary["std"] = std.tolist()
    summary["final_success_rate"] = (
        summary["rounds"][-1]["successes"] / summary["rounds"][-1]["episodes"]
        if summary["rounds"][-1]["episodes"]
        else math.nan
    )
    return summary


class DaggerPPO(PPO):
    """rsl-rl's PPO with the DAgger loss kept on (``DaggerConfig.ppo_epochs`` > 0): the scripted expert labels every
    state the PPO policy visits (its action as the task applies it, its phase and aimed grasp, stored beside the
    rollout), and after each PPO update ``ppo_epochs`` passes of :func:`dagger_loss` over the rollout, with an Adam
    of its own at ``ppo_learning_rate``, pull the actor back toward the expert. PPO alone moved a clone's actions by
    a fifth to two thirds of their ranges within five iterations at rsl-rl's smallest adaptive rate (1e-5) and
    lost its grasps (``docs/log/teacher.md``); the term keeps what the clone learned while PPO changes it.

    Args:
        dagger: the run's :class:`DaggerConfig` as a dict (``dataclasses.asdict``; its ``expert`` resolved for
            the task).
        *args, **kwargs: PPO's.

    The expert is built when the runner attaches the task (:meth:`construct_algorithm`). The fit's optimiser is
    saved in the checkpoint (``dagger_optimizer_state_dict``) and restored on resume.
    """

    def __init__(self, *args, dagger: dict, **kwargs):
        super().__init__(*args, **kwargs)
        from dqwarp.run_folder import config_fields

        fields = {k: v for k, v in dagger.items() if k != "expert"}
        self.dagger_cfg = DaggerConfig(**fields, expert=ExpertConfig(**config_fields(dagger["expert"], ExpertConfig)))
        self.dagger_optimizer = torch.optim.Adam(self.actor.parameters(), lr=self.dagger_cfg.ppo_learning_rate)
        self.expert = None

    @staticmethod
    def construct_algorithm(obs: TensorDict, env, cfg: dict, device: str) -> DaggerPPO:
        """PPO's construction, then :meth:`attach` to ``env`` (a :class:`~dqwarp.tasks.dqbench.BenchTask`)."""
        alg = PPO.construct_algorithm(obs, env, cfg, device)
        alg.attach(env, cfg["num_steps_per_env"])
        return alg

    def attach(self, task, steps: int, expert=None) -> None:
        """Build the labelling expert over ``task`` (default: a
        :class:`~dqwarp.policies.scripted.ScriptedExpert` of ``DaggerConfig.expert``) and the label buffers of a
        rollout of ``steps`` steps: the expert's raw actions (steps, worlds, 9), phases and aimed grasps (steps,
        worlds)."""
        from dqwarp.policies.scripted import ScriptedExpert

        n = task.num_envs
        self.expert = expert or ScriptedExpert(n, task.num_grasps, self.dagger_cfg.expert)
        self.scale = action_scale(task.cfg).to(self.device)
        self.labels = torch.zeros(steps, n, self.scale.shape[0], device=self.device)
        self.phases = torch.zeros(steps, n, dtype=torch.long, device=self.device)
        self.aims = torch.full((steps, n), -1, dtype=torch.long, device=self.device)

    def act(self, obs: TensorDict) -> torch.Tensor:
        """PPO's action; the expert labels ``obs`` beside it."""
        t = self.storage.step
        self.labels[t] = self.expert(obs)
        self.phases[t] = getattr(self.expert, "phase", 0)
        self.aims[t] = getattr(self.expert, "target_grasp", -1)
        return super().act(obs)

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        super().process_env_step(obs, rewards, dones, extras)
        self.expert.reset(dones)

    def update(self) -> dict[str, float]:
        """PPO's update, then the DAgger fit on the rollout; the fit's mean loss is logged as ``dagger``."""
        obs = self.storage.observations.flatten(0, 1)
        losses = super().update()
        cfg = self.dagger_cfg
        actor = self.actor
        if not any(p.requires_grad for p in actor.parameters()):  # the critic warm-up: the actor frozen
            losses["dagger"] = math.nan
            return losses
        model_cfg = getattr(self._raw_actor, "cfg", None)
        phase_heads = int(getattr(model_cfg, "phase_heads", 0))
        use_attention = cfg.attention_weight > 0.0 and bool(getattr(model_cfg, "use_gfm", False))
        y = self.labels.flatten(0, 1)
        phase = self.phases.flatten(0, 1).clamp(max=max(phase_heads - 1, 0))
        aim = self.aims.flatten(0, 1)
        weights = phase_class_weights(phase, phase_heads) if phase_heads and cfg.phase_balance else None
        m = y.shape[0]
        size = max(1, m // cfg.ppo_mini_batches)
        total, count = 0.0, 0
        for _ in range(cfg.ppo_epochs):
            perm = torch.randperm(m, device=y.device)
            for i in range(0, m, size):
                idx = perm[i : i + size]
                loss, mse, _, _, _ = dagger_loss(
                    actor, obs[idx], y[idx], self.scale, cfg, phase=phase[idx] if phase_heads else None,
                    phase_weights=weights, aim=aim[idx] if use_attention else None,
                )
                self.dagger_optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(actor.parameters(), self.max_grad_norm)
                self.dagger_optimizer.step()
                total += float(mse) * idx.shape[0]
                count += idx.shape[0]
        losses["dagger"] = total / max(count, 1)
        return losses

    def save(self) -> dict:
        state = super().save()
        state["dagger_optimizer_state_dict"] = self.dagger_optimizer.state_dict()
        return state

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        out = super().load(loaded_dict, load_cfg, strict)
        if "dagger_optimizer_state_dict" in loaded_dict:
            self.dagger_optimizer.load_state_dict(loaded_dict["dagger_optimizer_state_dict"])
        return out
