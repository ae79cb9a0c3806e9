"""Prototype: fine-tune a trained DNC on the CMPC objective through the closed loop.

Start states are drawn from the DNC's own flights (seed 3: neither training, evaluation
nor validation); from each, the DNC flies H control steps and the loss is the mean
over those steps of the CMPC stage cost J(p) + lambda |a|^2 of the scenario (the same
terms and weights CMPC optimises), differentiated through plant, features and network.

    python studies/closed_loop_tune.py MODEL --steps 300 --horizon 30 --lr 3e-5 --kmin 30 \
        --eval-every 100 --eval-runs 20
    python studies/closed_loop_tune.py MODEL --compare --eval-runs 20

``--compare`` only prints the mean stage cost J(p) of CMPC's and the DNC's flights at a
few control steps (the evaluation seed): the DNC's looser flock costs more, so the
objective does point towards CMPC's flock. docs/learning.md, section 2f, has what the
fine-tuning did.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--pool", type=int, default=32, help="flocks flown for start states")
    ap.add_argument("--refresh", type=int, default=100)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--eval-runs", type=int, default=100)
    ap.add_argument("--eval-every", type=int, default=0)
    ap.add_argument("--kmin", type=int, default=0, help="earliest start control step")
    ap.add_argument(
        "--terminal", action="store_true", help="J at the horizon's end only (+ lambda |a|^2)"
    )
    ap.add_argument("--compare", action="store_true", help="J along CMPC's and the DNC's flights")
    args = ap.parse_args()

    from neuroflock.api import trajectory_metrics
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.controllers.mpc import make_cmpc
    from neuroflock.costs.base import World, flock_cost
    from neuroflock.learning.modelio import load_model
    from neuroflock.plants import make_plant
    from neuroflock.scenarios import initial_state, scenario_of
    from neuroflock.simulation import make_dynamics, run_closed_loop, world_step
    from neuroflock.workflows.reproduce.profiles import PROFILES, paper_config

    model = load_model(args.model)
    cfg = paper_config(PROFILES["paper"].evaluations[model.scenario][0])
    scen = scenario_of(cfg)
    ctrl, params = make_dnc(model, scen, cfg.plant.amax)
    plant = make_plant(cfg.plant, scen.dim)
    dyn = make_dynamics(plant, scen, cfg.scenario.predator_factor)
    cm, cm_params = make_cmpc(dataclasses.replace(cfg, controller="cmpc"), scen)
    terms, w = cm.terms, cm.cost_weights
    print(f"terms {[t.name for t in terms]}, lam {w.lam}, rho {w.rho}")

    def stage(s):
        def one(p, q, o, g):
            return flock_cost(terms, p, World(o, q, g), w)

        return jax.vmap(one)(s.pos, s.pred_pos, s.obstacles, s.target)

    if args.compare:
        c = dataclasses.replace(cfg, runs=args.eval_runs)
        st = initial_state(c)
        for name, (ct, pr) in (("cmpc", (cm, cm_params)), ("dnc", (ctrl, params))):
            traj = run_closed_loop(ct, pr, st, dyn, c.control_steps)
            pos = jnp.asarray(traj.control_pos())  # (B, K, n, d)
            js = jax.vmap(lambda p: stage(st.replace(pos=p)), in_axes=1, out_axes=1)(pos)
            js = np.asarray(js)
            at = ", ".join(f"k={k} {js[:, k].mean():.1f}" for k in (10, 50, 100, 200, -1))
            d = trajectory_metrics(traj, c).summary()["final_diameter_mean"]
            print(f"{name}: D {d:.3f}, mean J {at}")
        return

    def loss_fn(net, state):
        p = {**params, "net": net}

        def body(c, _):
            s, carry = c
            acc, carry = ctrl.step(p, s, carry)
            s2, _ = world_step(dyn, s, acc)
            effort = w.lam * jnp.sum(acc * acc, axis=(1, 2))
            return (s2, carry), (effort if args.terminal else stage(s2) + effort)

        (end, _), js = jax.lax.scan(body, (state, ctrl.init(p, state)), None, length=args.horizon)
        # --terminal: the configuration the flock reaches counts, not the way there.
        return jnp.mean(js) + (jnp.mean(stage(end)) if args.terminal else 0.0)

    opt = optax.adam(args.lr)
    net = params["net"]
    opt_state = opt.init(net)

    @jax.jit
    def update(net, opt_state, state):
        loss, g = jax.value_and_grad(loss_fn)(net, state)
        upd, opt_state = opt.update(g, opt_state, net)
        return optax.apply_updates(net, upd), opt_state, loss

    def flights(net, seed, runs, first=0):
        c = dataclasses.replace(cfg, seed=seed, runs=runs, first_run=first)
        traj = run_closed_loop(ctrl, {**params, "net": net}, initial_state(c), dyn, c.control_steps)
        return c, traj

    rng = np.random.default_rng(0)

    def starts(pool, size):
        """``size`` start states drawn from flights ``pool`` at control steps >= kmin."""
        b = rng.integers(0, pool[0].shape[0], size)
        k = rng.integers(args.kmin, pool[0].shape[1], size)
        s0 = initial_state(dataclasses.replace(cfg, runs=size))
        return s0.replace(pos=jnp.asarray(pool[0][b, k]), vel=jnp.asarray(pool[1][b, k]))

    def pool_of(traj):
        return np.asarray(traj.control_pos()), np.asarray(traj.control_vel())  # (B, K, n, d)

    # Fixed start states (the first model's flights of seed 4): the loss on them shows
    # whether the optimisation makes progress at all, apart from the batches' spread.
    val_states = starts(pool_of(flights(net, 4, 16)[1]), args.batch)
    val_loss = jax.jit(loss_fn)

    def evaluate(net, label):
        c, traj = flights(net, 0, args.eval_runs)
        m = trajectory_metrics(traj, c).summary()
        print(
            f"{label}: D {m['final_diameter_mean']:.3f} (SD {m['final_diameter_sd']:.2f}) "
            f"VC {m['final_vc_mean']:.4f} IC {m.get('ic_rate', float('nan'))}, "
            f"loss on fixed starts {float(val_loss(net, val_states)):.3f}",
            flush=True,
        )
        return m

    evaluate(net, "before")
    pool = None
    t0 = time.perf_counter()
    for step in range(args.steps):
        if step % args.refresh == 0:  # new flocks of the current model
            pool = pool_of(flights(net, 3, args.pool, first=step)[1])
        net, opt_state, loss = update(net, opt_state, starts(pool, args.batch))
        if step % 20 == 0:
            took = time.perf_counter() - t0
            print(f"step {step} loss {float(loss):.3f} ({took:.0f} s)", flush=True)
        if args.eval_every and (step + 1) % args.eval_every == 0:
            evaluate(net, f"step {step + 1}")
    if not (args.eval_every and args.steps % args.eval_every == 0):  # else just flown
        evaluate(net, "after")


if __name__ == "__main__":
    main()
