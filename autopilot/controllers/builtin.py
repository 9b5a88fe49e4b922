"""The built-in controllers' factories: the one place vehicle parameters become controller settings.

Each factory takes a :class:`~autopilot.controllers.registry.ControllerContext` and reads the parameters
of its controller (docs/reference/parameters.md, :data:`autopilot.params.SPECS`): the LQR_ weights for the
fixed-span LQR, the GAME_ weights (the cost J's) for everything else, NASH_ for the game's solver, ADP_
for the ADP. The controllers that fly the learned model take its trims with TRIM_SRC 1
(:meth:`ControllerContext.model_trims`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .registry import ControllerContext

_LQR_Q = ("LQR_Q_V", "LQR_Q_ALPHA", "LQR_Q_THETA", "LQR_Q_Q", "LQR_Q_H")
_LQR_R = ("LQR_R_ELEV", "LQR_R_THR")
_GAME_Q = ("GAME_Q_V", "GAME_Q_ALPHA", "GAME_Q_THETA", "GAME_Q_Q", "GAME_Q_H")
_GAME_R = ("GAME_R_ELEV", "GAME_R_THR")

#: the parameter names (and prefixes) a controller is built from: a change to one rebuilds it
CONTROLLER_PARAM_PREFIXES = (
    "CTRL_TYPE",
    "LQR",
    "GAME_",
    "NASH_",
    "ADP_",
    "TRIM_SRC",
    "SPAN_RATE",
    "ACT_SPAN_RATE",
    "ELEV_LIMIT",
    "THR_M",
    "MPC_",
)


def _weights(
    ctx: ControllerContext, q_names: tuple[str, str, str, str, str], r_names: tuple[str, str]
) -> tuple[tuple[float, float, float, float, float], tuple[float, float]]:
    q_v, q_alpha, q_theta, q_q, q_h = (ctx.param(n) for n in q_names)
    r_elev, r_thr = (ctx.param(n) for n in r_names)
    return (q_v, q_alpha, q_theta, q_q, q_h), (r_elev, r_thr)


def lqr_fixed_span(ctx: ControllerContext):
    from .lqr import LqrFixedSpan, LqrWeights

    q, r = _weights(ctx, _LQR_Q, _LQR_R)
    return LqrFixedSpan(ctx.trims, LqrWeights(q, r), span=ctx.param("LQR_XI"))


def lqr_span_input(ctx: ControllerContext):
    from .lqr import LqrSpanInput

    q, r = _weights(ctx, _GAME_Q, _GAME_R)
    return LqrSpanInput(
        ctx.trims,
        q,
        r,
        ctx.param("LQRS_R_SPAN"),
        ctx.param("GAME_XI_E"),
        ctx.limits,
        ctx.param("SPAN_RATE_W"),
        ctx.span_now,
    )


def lqr_learned(ctx: ControllerContext):
    from .lqr import LqrLearned

    ctx.require_model("lqr_learned")
    q, r = _weights(ctx, _GAME_Q, _GAME_R)
    return LqrLearned(
        ctx.learned_trims(),
        q,
        r,
        ctx.param("LQRS_R_SPAN"),
        ctx.param("GAME_XI_E"),
        ctx.limits,
        ctx.param("SPAN_RATE_W"),
        ctx.span_now,
    )


def _game_limits(ctx: ControllerContext) -> dict:
    """The span's place in the games (GAME_SPAN_STATE), its limits and where it is."""
    return dict(
        span_state=bool(ctx.param("GAME_SPAN_STATE")),
        limits=ctx.limits,
        rate_w=ctx.param("SPAN_RATE_W"),
        span_now=ctx.span_now,
    )


def _csdre(mode: str):
    def factory(ctx: ControllerContext):
        from .csdre import CsdreController, GameWeights
        from .sdc import SPAN_ESTIMATORS

        q, r = _weights(ctx, _GAME_Q, _GAME_R)
        r_a = ctx.param("GAME_RA_PAPER" if mode == "paper" else "GAME_RA_MANI")
        return CsdreController(
            ctx.model_trims(),
            ctx.model,
            mode,
            GameWeights(q, r, r_a, ctx.param("GAME_RA_MANI")),
            xi_e=ctx.param("GAME_XI_E"),
            eps=ctx.param("NASH_EPS"),
            budget_s=ctx.param("NASH_BUDGET"),
            max_iter=int(ctx.param("NASH_MAX_ITER")),
            pipelined=bool(ctx.param("NASH_PIPELINE")),
            span_estimator=SPAN_ESTIMATORS[int(ctx.param("GAME_SPAN_EST"))],
            own_throttle=ctx.param("GAME_OWN_THR"),
            **_game_limits(ctx),
        )

    factory.__name__ = f"csdre_{mode}"
    return factory


def sdre_coop(ctx: ControllerContext):
    """The cooperative SDRE on the game's model, factorization and weights (GAME_, NASH_ as csdre_manifold); with
    a morphing player's own objective (GAME_OWN_THR) the team's cost is the total: R_thr + GAME_OWN_THR."""
    from .csdre import GameWeights
    from .sdre_coop import SdreCoop

    q, (r_e, r_t) = _weights(ctx, _GAME_Q, _GAME_R)
    weights = GameWeights(
        q, (r_e, r_t + ctx.param("GAME_OWN_THR")), ctx.param("GAME_RA_MANI"), ctx.param("GAME_RA_MANI")
    )
    return SdreCoop(
        ctx.model_trims(),
        ctx.model,
        weights,
        xi_e=ctx.param("GAME_XI_E"),
        eps=ctx.param("NASH_EPS"),
        budget_s=ctx.param("NASH_BUDGET"),
        max_iter=int(ctx.param("NASH_MAX_ITER")),
        pipelined=bool(ctx.param("NASH_PIPELINE")),
        **_game_limits(ctx),
    )


def adp(ctx: ControllerContext):
    """The ADP from ADP_* and the GAME_ weights; ADP_MODEL 1 flies the learned model (and its trims)."""
    from .adp import INITS, AdpController, AdpSettings
    from .adp_learning import AdpGains
    from .adp_model import MODEL_KINDS

    p = ctx.param
    gains = AdpGains(kc=p("ADP_KC"), ka1=p("ADP_KA1"), ka2=p("ADP_KA2"), beta=p("ADP_BETA"), nu=p("ADP_NU"))
    q, r = _weights(ctx, _GAME_Q, _GAME_R)
    settings = AdpSettings(
        q=q,
        r=r,
        r_span=p("ADP_R_SPAN"),
        model=MODEL_KINDS[int(p("ADP_MODEL"))],
        init=INITS[int(p("ADP_INIT"))],
        degree=int(p("ADP_DEGREE")),
        points=int(p("ADP_POINTS")),
        iterations=int(p("ADP_ITERS")),
        every=int(p("ADP_EVERY")),
        pre_iterations=int(p("ADP_PRE")),
        pre_points=int(p("ADP_PRE_PTS")),
        pre_per_step=int(p("ADP_PRE_STEP")),
        radius=p("ADP_RADIUS"),
        radius_pre=p("ADP_RAD_PRE"),
        gains=gains,
        w_max=p("ADP_W_MAX"),
        margin=p("ADP_MARGIN"),
        xi_e=p("GAME_XI_E"),
        seed=int(p("ADP_SEED")),
    )
    trims = ctx.model_trims() if p("ADP_MODEL") == 1 else ctx.trims
    return AdpController(trims, ctx.model, settings, ctx.limits, ctx.span_now)


def mpc(ctx: ControllerContext):
    """The MPC on the learned model and its own trims, J's weights (GAME_), MPC_* for the rest; travel read
    from ELEV_LIMIT, THR_MIN, THR_MAX at every solve, the soft airspeed floor from AIRSPEED_MIN."""
    from .base import ActuatorLimits
    from .mpc import MpcController, MpcSettings

    ctx.require_model("mpc")
    from .mpc import PHYSICS_STEP_S

    p = ctx.param
    dt_s = max(1, round(p("MPC_DT") / PHYSICS_STEP_S)) * PHYSICS_STEP_S  # a whole number of physics steps
    q, r = _weights(ctx, _GAME_Q, _GAME_R)
    settings = MpcSettings(
        q=q,
        r=r,
        r_span=p("MPC_R_SPAN"),
        horizon=int(p("MPC_HORIZON")),
        dt_s=dt_s,
        max_iter=int(p("MPC_MAX_ITER")),
        budget_s=p("MPC_BUDGET"),
        eps=p("MPC_EPS"),
        elevator_rate_rad_s=p("MPC_ELEV_RATE"),
        throttle_rate_pct_s=p("MPC_THR_RATE"),
        span_rate_per_s=min(p("MPC_SPAN_RATE"), ctx.limits.span_rate_per_s),  # the slower: a slow span measured
        alpha_max_rad=p("MPC_ALPHA_MAX"),
        airspeed_min_m_s=p("AIRSPEED_MIN"),
        soft_weight=p("MPC_SOFT_W"),
        xi_e=p("GAME_XI_E"),
    )
    return MpcController(ctx.learned_trims(), ctx.model, settings, limits=lambda: ActuatorLimits.from_params(p))


BUILTINS = {
    "lqr_fixed_span": lqr_fixed_span,
    "lqr_span_input": lqr_span_input,
    "csdre_paper": _csdre("paper"),
    "csdre_manifold": _csdre("manifold"),
    "adp": adp,
    "lqr_learned": lqr_learned,
    "sdre_coop": sdre_coop,
    "mpc": mpc,
}
