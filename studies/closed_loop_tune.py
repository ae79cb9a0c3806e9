"""Prototype: fine-tune a trained DNC on the CMPC objective through the closed loop.

Start states are drawn from the DNC's own flights (seed 3: neither training, evaluation
nor validation); from each, the DNC flies H control steps and the loss is the mean
over those steps of the CMPC stage cost J(p) + lambda |a|^2 of the scenario (the same
terms and weights CMPC optimises), differentiated through plant, features and network.

    python studies/closed_loop_tune.py MODEL --steps 300 --horizon 20 --lr 1e-4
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
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    from neuroflock.api import trajectory_metrics
    from neuroflock.controllers.dnc import make_dnc
    from neuroflock.controllers.mpc import make_cmpc
    from neuroflock.costs.base import World, flock_cost
    from neuroflock.learning.modelio import load_model
    from neuroflock.plants import make_plant
    from neuroflock.scenarios import initial_state, scenario_of
    from neuroflock.simulation import make_dynamics, run_closed_loop, world_step
    from neuroflock.workflows.reproduce import PROFILES, paper_config

    model = load_model(args.model)
    cfg = paper_config(PROFILES["paper"].evaluations[model.scenario][0])
    scen = scenario_of(cfg)
    ctrl, params = make_dnc(model, scen, cfg.plant.amax)
    plant = make_plant(cfg.plant, scen.dim)
    dyn = make_dynamics(plant, scen, cfg.scenario.predator_factor)
    cm, _ = make_cmpc(dataclasses.replace(cfg, controller="cmpc"), scen)
    terms, w = cm.terms, cm.cost_weights
    print(f"terms {[t.name for t in terms]}, lam {w.lam}, rho {w.rho}")

    def stage(s):
        def one(p, q, o, g):
            return flock_cost(terms, p, World(o, q, g), w)

        return jax.vmap(one)(s.pos, s.pred_pos, s.obstacles, s.target)

    def loss_fn(net, state):
        p = {**params, "net": net}

        def body(c, _):
            s, carry = c
            acc, carry = ctrl.step(p, s, carry)
            s2, _ = world_step(dyn, s, acc)
            j = stage(s2) + w.lam * jnp.sum(acc * acc, axis=(1, 2))
            return (s2, carry), j

        _, js = jax.lax.scan(body, (state, ctrl.init(p, state)), None, length=args.horizon)
        return jnp.mean(js)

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

    def evaluate(net, label):
        c, traj = flights(net, 0, args.eval_runs)
        m = trajectory_metrics(traj, c).summary()
        print(
            f"{label}: D {m['final_diameter_mean']:.3f} (SD {m['final_diameter_sd']:.2f}) "
            f"VC {m['final_vc_mean']:.4f} IC {m.get('ic_rate', float('nan'))}",
            flush=True,
        )
        return m

    evaluate(net, "before")
    rng = np.random.default_rng(0)
    pool = None
    t0 = time.perf_counter()
    for step in range(args.steps):
        if step % args.refresh == 0:
            _, traj = flights(net, 3, args.pool, first=step)
            pos, vel = traj.control_pos(), traj.control_vel()  # (B, K, n, d)
            pool = (np.asarray(pos), np.asarray(vel))
        b = rng.integers(0, pool[0].shape[0], args.batch)
        k = rng.integers(args.kmin, pool[0].shape[1], args.batch)
        s0 = initial_state(dataclasses.replace(cfg, runs=args.batch))
        s0 = s0.replace(pos=jnp.asarray(pool[0][b, k]), vel=jnp.asarray(pool[1][b, k]))
        net, opt_state, loss = update(net, opt_state, s0)
        if step % 20 == 0:
            took = time.perf_counter() - t0
            print(f"step {step} loss {float(loss):.3f} ({took:.0f} s)", flush=True)
        if args.eval_every and (step + 1) % args.eval_every == 0:
            evaluate(net, f"step {step + 1}")
    evaluate(net, "after")


if __name__ == "__main__":
    main()
