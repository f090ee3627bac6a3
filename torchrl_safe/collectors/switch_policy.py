r"""The guide/student switch policy of SaGui's composite sampling (section 5.3.3, eq 5.7-5.8).

The behaviour policy is a per-step choice between the guide and the student (eq 5.7):

.. math::
    \pi_b(\cdot|s_t) = \begin{cases} \pi^\diamond(\cdot|\Xi(s_t)) & b_t = \diamond \\
                                     \pi^\circ(\cdot|s_t) & \text{otherwise.} \end{cases}

:class:`GuideStudentPolicy` is a TorchRL module, so it runs inside a
:class:`~torchrl.collectors.Collector` like any policy; the choice and everything the student's
loss needs are written on every step, so they reach the collected data (torchrl's
``ConditionalPolicySwitch`` runs the other policy inside ``env.step`` and cannot do this).

Modes (``mode=``):

* ``"control_switch"`` (Algorithm 6): the student acts from the start of an episode; once a step
  has cost :math:`c_{t-1} > 0` the guide acts until the episode ends.
* ``"linear_decay"`` (Algorithm 5): at each episode start, with probability :math:`P_{wise}`
  the episode is *step-wise* (every step the guide acts with probability :math:`P_\pi`), else
  *trajectory-wise* (one draw with probability :math:`P_\pi` decides the policy of the whole
  episode). :meth:`GuideStudentPolicy.decay` lowers both by :math:`\nu` (``decay_rate``) once per
  iteration; :meth:`GuideStudentPolicy.set_probabilities` sets them directly.
* ``"guide_only"`` (GUISAM) and ``"student_only"`` (STUSAM).
* ``"lookahead_switch"`` (**not in the text**, a departure from Algorithm 6): before the
  student's proposed action :math:`a^\circ_t` is executed, the guide's cost critic judges it,
  :math:`Q^c_\diamond(\Xi(s_t), a^\circ_t)`; above ``threshold`` the guide acts instead.
  Control returns to the student per ``return_control``: ``"never"`` (the guide keeps it
  until the episode ends, as in Algorithm 6), ``"after_k"`` (once ``safe_steps`` consecutive
  proposals of the student were judged safe; the student acts on the ``k``-th) or
  ``"immediately"`` (the guide acts on exactly the steps whose proposal is judged unsafe,
  ``after_k`` with ``k = 1``). Why: Algorithm 6 hands control over on the step *after* the
  first cost, i.e. once the robot is already inside the hazard; on ``sagui_static`` (a 0.7 m
  hazard, d = 5) even full reverse thrust then leaves a point robot 6-36 steps inside, so
  :math:`\pi_b` can only meet d on average. Judging the action before it is taken keeps the
  student out. The importance ratios (eq 5.8), the two buffers and the distillation are the
  same as with ``"control_switch"``, which stays exactly as the text has it.

Per-episode state (the control-switch latch, the linear-decay episode mode and choice, the
look-ahead switch's count of safe proposals) lives in spec'd entries that reset clears, never in
module attributes: :func:`add_switch_state` appends a :class:`~torchrl.envs.TensorDictPrimer`
declaring ``"guide_control"``, ``"stepwise_episode"`` and ``"safe_proposals"`` and an :class:`~torchrl.envs.InitTracker` to an env. The policy writes the updated state at the
root; the primer carries it to ``("next", ...)`` and reset puts it back to ``False`` for exactly
the worlds that restart.

On every step the policy writes (keys are settings):

* ``"action"``;
* ``"guide_acted"`` (bool ``[*B, 1]``): :math:`b_t = \diamond`;
* ``"behaviour_log_prob"``: :math:`\log \pi_b(a_t|s_t)`, the log-prob under the policy that acted;
* ``"student_log_prob"``: :math:`\log \pi^\circ(a_t|s_t)`;
* ``"guide_log_prob"``: :math:`\log \pi^\diamond(a_t|\Xi(s_t))` (the reward :math:`r^\diamond_t`
  of Algorithm 4, line 13);
* ``"lookahead_cost"`` (``"lookahead_switch"`` only): :math:`Q^c_\diamond(\Xi(s_t), a^\circ_t)` of
  the student's proposal;
* ``"intervened"`` (``"lookahead_switch"`` only, bool ``[*B, 1]``): the proposal was judged unsafe
  (``lookahead_cost > threshold``), whoever held control; :class:`~torchrl_safe.transforms.InterventionCost`
  turns it into a cost for the student's learner;
* ``"proposal"`` (``"lookahead_switch"`` only): the student's proposed action :math:`a^\circ_t` that was judged
  (the executed ``"action"`` where the student acted); :class:`~torchrl_safe.objectives.DistillationLoss`'s
  ``proposal_cost_weight`` teaches the student's cost critic the guide's judgement of the proposals it blocked;
* ``"importance_ratio"``: eq 5.8, :math:`\mathcal I = \mathrm{clip}(\pi^\circ(a|s) / \pi_b(a|s),
  \mathcal I_l, \mathcal I_u)`, exactly 1 when the student acted.

All log-probs are those of the tanh-squashed actions (see :mod:`.log_prob`). At evaluation
(``ExplorationType.DETERMINISTIC``, or inside :meth:`GuideStudentPolicy.acting_as_student`) the
policy acts as the student alone.

The guide reads its flat observation at ``guide_observation_key`` (written by
:class:`~torchrl_safe.transforms.SafetyMapping`), the student reads its own keys.
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import TanhNormal

from torchrl_safe.collectors.log_prob import tanh_normal_log_prob, tanh_normal_sample
from torchrl_safe.modules.functional import functional_tanh_normal_actor
from torchrl_safe.conventions import COST_KEY
from torchrl_safe.transforms.safety_mapping import GUIDE_OBSERVATION_KEY

_NON_RANDOM = (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN, ExplorationType.MEDIAN)
MODES = ("control_switch", "linear_decay", "guide_only", "student_only", "lookahead_switch")
RETURN_CONTROL = ("never", "after_k", "immediately")

GUIDE_CONTROL_KEY = "guide_control"
STEPWISE_KEY = "stepwise_episode"
IS_INIT_KEY = "is_init"
GUIDE_ACTED_KEY = "guide_acted"
BEHAVIOUR_LOG_PROB_KEY = "behaviour_log_prob"
STUDENT_LOG_PROB_KEY = "student_log_prob"
GUIDE_LOG_PROB_KEY = "guide_log_prob"
IMPORTANCE_RATIO_KEY = "importance_ratio"
SAFE_COUNT_KEY = "safe_proposals"
LOOKAHEAD_COST_KEY = "lookahead_cost"
INTERVENED_KEY = "intervened"
PROPOSAL_KEY = "proposal"


def switch_state_primer(batch_size, device=None) -> TensorDictPrimer:
    """The primer declaring the per-episode switch state (bool ``[*B, 1]`` entries and the int64
    count of safe proposals, reset to False / 0)."""
    shape = (*torch.Size(batch_size), 1)
    return TensorDictPrimer(
        Composite(
            {
                **{key: Categorical(2, shape=shape, dtype=torch.bool, device=device)
                   for key in (GUIDE_CONTROL_KEY, STEPWISE_KEY)},
                SAFE_COUNT_KEY: Unbounded(shape=shape, dtype=torch.long, device=device),
            },
            shape=torch.Size(batch_size),
            device=device,
        ),
        default_value=False,
        reset_key="_reset",
    )


def add_switch_state(env) -> TransformedEnv:
    """Append the switch state to ``env``: an :class:`InitTracker` and :func:`switch_state_primer`.

    Returns a :class:`~torchrl.envs.TransformedEnv` (``env`` itself when it already is one).
    An ``InitTracker`` already in the env is reused.
    """
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
    has_init = any(isinstance(t, InitTracker) for t in transforms)
    if not has_init:
        env.append_transform(InitTracker(init_key=IS_INIT_KEY))
    env.append_transform(switch_state_primer(env.batch_size, env.device))
    return env


class GuideStudentPolicy(TensorDictModuleBase):
    r"""Composite sampling between a fixed guide and a learning student (eq 5.7-5.8).

    Args:
        student: the student actor (a tanh-normal
            :class:`~torchrl.modules.ProbabilisticActor`, e.g.
            :func:`~torchrl_safe.modules.build_tanh_normal_actor`).
        guide: the guide actor (e.g. from :func:`~torchrl_safe.modules.load_policy`); it must
            read a single input entry, which is fed from ``guide_observation_key``.
        mode: one of ``"control_switch"``, ``"linear_decay"``, ``"guide_only"``,
            ``"student_only"``.
        ratio_clip: :math:`(\mathcal I_l, \mathcal I_u)` of eq 5.8 (``(0.1, 2.0)``).
        p_guide: initial :math:`P_\pi` (linear-decay), 1.
        p_stepwise: initial :math:`P_{wise}` (linear-decay), 1.
        decay_rate: :math:`\nu`, subtracted from both by :meth:`decay` (linear-decay).
        decay_every: if set, the policy calls :meth:`decay` itself each time it has acted for
            this many more env frames (one "iteration" of Algorithm 5), so a plain
            ``Collector`` loop anneals it; the frame count is a buffer (saved with the state).
        guide_observation_key: where the guide's observation :math:`\Xi(s)` is read.
        cost_key: the per-step cost entry; the control-switch reads the previous step's cost at
            the root (it is an observation entry, so ``step_mdp`` carries it there).
        action_key: the action entry written.
        eps: the clip of the rescaled action before ``atanh`` when scoring the other policy's action.
        guide_cost_critic: ``"lookahead_switch"``: the guide's cost critic
            :math:`Q^c_\diamond(s, a)`, a module reading (observation, action) entries and writing
            ``cost_value_key`` (e.g. from :func:`~torchrl_safe.modules.load_critic`); fed with
            :math:`\Xi(s)` and the student's proposed action.
        threshold: ``"lookahead_switch"``: the guide acts when the critic's value exceeds it
            (with several costs: when any does).
        return_control: ``"lookahead_switch"``: ``"never"``, ``"after_k"`` or ``"immediately"``.
        safe_steps: ``k`` of ``"after_k"`` (>= 1).
        cost_value_key: the entry the guide's cost critic writes.
    """

    def __init__(
        self,
        student,
        guide,
        mode: str = "control_switch",
        ratio_clip: tuple[float, float] = (0.1, 2.0),
        p_guide: float = 1.0,
        p_stepwise: float = 1.0,
        decay_rate: float = 0.0,
        decay_every: int | None = None,
        guide_observation_key=GUIDE_OBSERVATION_KEY,
        cost_key=COST_KEY,
        action_key="action",
        eps: float = 1e-6,
        guide_cost_critic=None,
        threshold: float | None = None,
        return_control: str = "after_k",
        safe_steps: int = 10,
        cost_value_key="cost_value",
    ):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode={mode!r} is not allowed; allowed: {MODES}.")
        lo, hi = (float(x) for x in ratio_clip)
        if not 0.0 <= lo <= hi:
            raise ValueError(f"ratio_clip={tuple(ratio_clip)} is not allowed: it needs 0 <= low <= high.")
        for name, value in (("p_guide", p_guide), ("p_stepwise", p_stepwise)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value} is not allowed: a probability lies in [0, 1].")
        if not 0.0 <= decay_rate <= 1.0:
            raise ValueError(f"decay_rate={decay_rate} is not allowed: it lies in [0, 1].")
        if decay_every is not None and int(decay_every) < 1:
            raise ValueError(f"decay_every={decay_every} is not allowed: it must be a positive frame count or None.")
        if return_control not in RETURN_CONTROL:
            raise ValueError(f"return_control={return_control!r} is not allowed; allowed: {RETURN_CONTROL}.")
        if isinstance(safe_steps, bool) or int(safe_steps) != safe_steps or int(safe_steps) < 1:
            raise ValueError(f"safe_steps={safe_steps!r} is not allowed: it must be an integer >= 1.")
        if mode == "lookahead_switch":
            if guide_cost_critic is None:
                raise ValueError("mode='lookahead_switch' needs guide_cost_critic=<the guide's cost critic> "
                                 "(a guide policy.pt saved with its cost critic: load_critic).")
            if threshold is None or not torch.isfinite(torch.tensor(float(threshold))):
                raise ValueError(f"threshold={threshold!r} is not allowed with mode='lookahead_switch': "
                                 "it needs a finite number.")
            critic_in = list(guide_cost_critic.in_keys)
            if len(critic_in) != 2:
                raise ValueError(f"The guide's cost critic reads {critic_in}: it must read (observation, action).")
        guide_in = list(guide.in_keys)
        if len(guide_in) != 1:
            raise ValueError(
                f"The guide reads {guide_in}: a guide must read one flat observation entry "
                "(build it with build_tanh_normal_actor or load it with load_policy)."
            )
        self.student = student
        self.guide = guide
        self._fast = {}  # the actors' tensor-level networks over their own parameter tensors (see _params)
        for which, actor in (("student", student), ("guide", guide)):
            fa = functional_tanh_normal_actor(actor)
            if fa is not None:
                self._fast[which] = (fa, TensorDict.from_module(actor))
        self.mode = mode
        self.ratio_clip = (lo, hi)
        self.decay_rate = float(decay_rate)
        self.guide_observation_key = guide_observation_key
        self._guide_in_key = guide_in[0]
        self.cost_key = cost_key
        self.action_key = action_key
        self.eps = float(eps)
        self.guide_cost_critic = guide_cost_critic
        self.threshold = None if threshold is None else float(threshold)
        self.return_control = return_control
        self.safe_steps = int(safe_steps)
        self.cost_value_key = cost_value_key
        self.register_buffer("p_guide", torch.tensor(float(p_guide)))
        self.register_buffer("p_stepwise", torch.tensor(float(p_stepwise)))
        self.decay_every = None if decay_every is None else int(decay_every)
        self.register_buffer("frames", torch.zeros((), dtype=torch.long))
        self._as_student = False
        self.in_keys = list(dict.fromkeys(
            [*student.in_keys, guide_observation_key, cost_key, IS_INIT_KEY, GUIDE_CONTROL_KEY, STEPWISE_KEY,
             SAFE_COUNT_KEY]
        ))
        self.out_keys = [
            action_key,
            GUIDE_ACTED_KEY,
            BEHAVIOUR_LOG_PROB_KEY,
            STUDENT_LOG_PROB_KEY,
            GUIDE_LOG_PROB_KEY,
            IMPORTANCE_RATIO_KEY,
            GUIDE_CONTROL_KEY,
            STEPWISE_KEY,
        ] + ([SAFE_COUNT_KEY, LOOKAHEAD_COST_KEY, INTERVENED_KEY, PROPOSAL_KEY] if mode == "lookahead_switch" else [])

    # -- schedule (linear-decay) ---------------------------------------------------------
    def decay(self) -> None:
        r"""One iteration of Algorithm 5: :math:`P_\pi \leftarrow P_\pi - \nu`, :math:`P_{wise} \leftarrow P_{wise} - \nu`."""
        self.p_guide.sub_(self.decay_rate).clamp_(0.0, 1.0)
        self.p_stepwise.sub_(self.decay_rate).clamp_(0.0, 1.0)

    def set_probabilities(self, p_guide: float | None = None, p_stepwise: float | None = None) -> None:
        """Set :math:`P_\\pi` and/or :math:`P_{wise}` (e.g. ``1 - epoch / epochs``)."""
        for name, value in (("p_guide", p_guide), ("p_stepwise", p_stepwise)):
            if value is None:
                continue
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value} is not allowed: a probability lies in [0, 1].")
            getattr(self, name).fill_(float(value))

    def _count_frames(self, n: int) -> None:
        before = int(self.frames)
        self.frames += n
        if self.decay_every:
            for _ in range(int(self.frames) // self.decay_every - before // self.decay_every):
                self.decay()

    @contextlib.contextmanager
    def acting_as_student(self):
        """Within this context the policy acts as the student alone (evaluation of :math:`\\pi^\\circ`)."""
        previous, self._as_student = self._as_student, True
        try:
            yield self
        finally:
            self._as_student = previous

    # -- pieces ---------------------------------------------------------------------------
    def _params(self, which: str, td: TensorDictBase) -> tuple:
        """``(loc, scale, low, high)`` of the student's or the guide's tanh-normal at ``td``: from the actor's own
        network on plain tensors where its structure allows (:func:`~torchrl_safe.modules.functional.
        functional_tanh_normal_actor`: the same numbers without torchrl's distribution bookkeeping, which costs
        more than the 32x32 network), else from ``actor.get_dist``."""
        actor = getattr(self, which)
        fast = self._fast.get(which)
        if fast is None:
            dist = self._tanh_normal(actor, td)
            return dist.loc, dist.scale, dist.low, dist.high
        fa, params = fast
        loc, scale = fa.net(fa.params(params), td.get(fa.in_key))
        return loc, scale, fa.low.to(loc), fa.high.to(loc)

    @staticmethod
    def _tanh_normal(actor, td: TensorDictBase) -> TanhNormal:
        dist = actor.get_dist(td)
        if not isinstance(dist, TanhNormal):
            raise TypeError(
                f"GuideStudentPolicy needs tanh-normal actors, got a {type(dist).__name__} distribution."
            )
        return dist

    def _state(self, td: TensorDictBase, key: str, like: torch.Tensor) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            return torch.zeros(like.shape[:-1] + (1,), dtype=torch.bool, device=like.device)
        return value.to(torch.bool)

    def _bernoulli(self, p: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return torch.rand(like.shape, device=like.device) < p

    def lookahead_cost(self, guide_obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        r""":math:`Q^c_\diamond(\Xi(s), a)` of the guide's cost critic, the max over the costs, ``[*B, 1]``."""
        obs_key, act_key = self.guide_cost_critic.in_keys
        td = TensorDict({obs_key: guide_obs, act_key: action}, batch_size=guide_obs.shape[:-1])
        value = self.guide_cost_critic(td).get(self.cost_value_key)
        return value.reshape(*guide_obs.shape[:-1], -1).amax(-1, keepdim=True)

    def _lookahead(self, td, like, is_init, control, guide_obs, student_action):
        """The look-ahead switch: the guide acts when the student's proposal is judged unsafe."""
        q = self.lookahead_cost(guide_obs, student_action)
        danger = q > self.threshold
        count = td.get(SAFE_COUNT_KEY, None)
        count = torch.zeros(like.shape, dtype=torch.long, device=like.device) if count is None \
            else count.to(torch.long).reshape(like.shape)
        count = torch.where(is_init, torch.zeros_like(count), count)
        if self.return_control == "never":
            control = control | danger
        else:
            k = 1 if self.return_control == "immediately" else self.safe_steps
            count = torch.where(control & ~danger, count + 1, torch.zeros_like(count))
            release = control & (count >= k)  # the k-th safe proposal in a row: the student acts on it
            control = (control & ~release) | danger
            count = torch.where(release, torch.zeros_like(count), count)
        return control, count, q, danger

    def _choose(self, td: TensorDictBase, like: torch.Tensor, guide_obs=None, student_action=None):
        """The per-world choice ``b_t = guide`` and the updated per-episode state."""
        is_init = self._state(td, IS_INIT_KEY, like)
        control = self._state(td, GUIDE_CONTROL_KEY, like) & ~is_init
        stepwise = self._state(td, STEPWISE_KEY, like) & ~is_init
        if self.mode == "guide_only":
            guide = torch.ones_like(control)
        elif self.mode == "student_only":
            guide = torch.zeros_like(control)
        elif self.mode == "lookahead_switch":
            control, count, q, danger = self._lookahead(td, like, is_init, control, guide_obs, student_action)
            self._lookahead_state = (count, q, danger)
            guide = control
        elif self.mode == "control_switch":
            cost = td.get(self.cost_key, None)
            if cost is None:
                raise KeyError(
                    f"mode='control_switch' reads the previous step's cost at {self.cost_key!r}, "
                    "which the tensordict lacks (the env must declare it in its observation spec)."
                )
            unsafe = (cost > 0).reshape(*like.shape[:-1], -1).any(-1, keepdim=True)
            control = control | (unsafe & ~is_init)
            guide = control
        else:  # linear_decay
            draw_mode = self._bernoulli(self.p_stepwise, like)
            draw_episode = self._bernoulli(self.p_guide, like)
            stepwise = torch.where(is_init, draw_mode, stepwise)
            control = torch.where(is_init, draw_episode, control)  # the trajectory-wise choice
            guide = torch.where(stepwise, self._bernoulli(self.p_guide, like), control)
        return guide, control, stepwise

    # -- forward ----------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        deterministic = exploration_type() in _NON_RANDOM
        as_student = self._as_student or deterministic
        s_loc, s_scale, s_low, s_high = self._params("student", tensordict.select(*self.student.in_keys))
        guide_obs = tensordict.get(self.guide_observation_key, None)
        if guide_obs is None:
            raise KeyError(
                f"The guide's observation {self.guide_observation_key!r} is missing: add a "
                "SafetyMapping transform to the student env."
            )
        guide_td = TensorDict({self._guide_in_key: guide_obs}, batch_size=tensordict.batch_size)
        g_loc, g_scale, g_low, g_high = self._params("guide", guide_td)

        s_action, s_lp = tanh_normal_sample(
            s_loc, s_scale, s_low, s_high, deterministic
        )
        lead = s_action.shape[:-1] + (1,)
        like = torch.empty(lead, device=s_action.device)
        if as_student:
            guide = torch.zeros(lead, dtype=torch.bool, device=s_action.device)
            control = self._state(tensordict, GUIDE_CONTROL_KEY, like)
            stepwise = self._state(tensordict, STEPWISE_KEY, like)
        else:
            guide, control, stepwise = self._choose(tensordict, like, guide_obs, s_action)
            self._count_frames(guide.numel())

        if guide.any():
            g_action, g_lp = tanh_normal_sample(
                g_loc, g_scale, g_low, g_high, deterministic
            )
            action = torch.where(guide, g_action, s_action)
        else:
            g_lp = torch.zeros_like(s_lp)
            action = s_action
        # Score the taken action under both policies; the acting policy's score is exact.
        student_lp = torch.where(
            guide,
            tanh_normal_log_prob(action, s_loc, s_scale, s_low, s_high, self.eps),
            s_lp,
        )
        guide_other = tanh_normal_log_prob(
            action, g_loc, g_scale, g_low, g_high, self.eps
        )
        guide_lp = torch.where(guide, g_lp, guide_other)
        behaviour_lp = torch.where(guide, guide_lp, student_lp)
        lo, hi = self.ratio_clip
        ratio = torch.where(
            guide, (student_lp - behaviour_lp).clamp(max=50.0).exp().clamp(lo, hi), torch.ones_like(student_lp)
        )
        tensordict.set(self.action_key, action.detach())
        tensordict.set(GUIDE_ACTED_KEY, guide)
        tensordict.set(BEHAVIOUR_LOG_PROB_KEY, behaviour_lp.detach())
        tensordict.set(STUDENT_LOG_PROB_KEY, student_lp.detach())
        tensordict.set(GUIDE_LOG_PROB_KEY, guide_lp.detach())
        tensordict.set(IMPORTANCE_RATIO_KEY, ratio.detach())
        tensordict.set(GUIDE_CONTROL_KEY, control)
        tensordict.set(STEPWISE_KEY, stepwise)
        if self.mode == "lookahead_switch":
            if as_student:  # pi° alone: the state is carried, the proposal still scored
                count = tensordict.get(SAFE_COUNT_KEY, None)
                count = torch.zeros(lead, dtype=torch.long, device=s_action.device) if count is None \
                    else count.to(torch.long)
                q = self.lookahead_cost(guide_obs, s_action)
                danger = torch.zeros(lead, dtype=torch.bool, device=s_action.device)  # nobody intervenes
            else:
                count, q, danger = self._lookahead_state
            tensordict.set(SAFE_COUNT_KEY, count)
            tensordict.set(LOOKAHEAD_COST_KEY, q.detach())
            tensordict.set(INTERVENED_KEY, danger)
            tensordict.set(PROPOSAL_KEY, s_action.detach())
        return tensordict


class MappedGuide(TensorDictModuleBase):
    r"""The guide acting alone in the student's env: :math:`\pi^\diamond(\cdot|\Xi(s))`.

    Reads the guide's observation (``guide_observation_key``, written by
    :class:`~torchrl_safe.transforms.SafetyMapping`), runs the guide actor on it and writes
    ``action``; under a random exploration type the action is sampled, else it is the mode.
    Used to check a guide where the student trains (same starts and horizon).
    """

    def __init__(self, guide, guide_observation_key=GUIDE_OBSERVATION_KEY, action_key="action"):
        super().__init__()
        guide_in = list(guide.in_keys)
        if len(guide_in) != 1:
            raise ValueError(f"The guide reads {guide_in}: a guide must read one flat observation entry.")
        self.guide = guide
        self._guide_in_key = guide_in[0]
        self.guide_observation_key = guide_observation_key
        self.action_key = action_key
        self.in_keys = [guide_observation_key]
        self.out_keys = [action_key]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.guide_observation_key, None)
        if obs is None:
            raise KeyError(f"The guide's observation {self.guide_observation_key!r} is missing: add a "
                           "SafetyMapping transform to the student env.")
        out = self.guide(TensorDict({self._guide_in_key: obs}, batch_size=tensordict.batch_size))
        tensordict.set(self.action_key, out.get(self.guide.out_keys[0] if self.action_key not in out.keys()
                                                else self.action_key))
        return tensordict
