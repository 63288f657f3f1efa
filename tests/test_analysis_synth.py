"""Small synthetic study tables for the analysis tests (generated, seeded)."""
import numpy as np
import pandas as pd

from analysis.report import StudyTables

LOCK = {"beta": 0.05, "lambda_ref": 2.0, "tau_energy": 1.0, "tau_distance": 0.5}


def synth_tables(seed: int = 0, n_formal: int = 5) -> StudyTables:
    rng = np.random.default_rng(seed)
    rows = []
    k = 0

    def add(stage, kind, cond, s, ret, length, status="done", **params):
        nonlocal k
        k += 1
        rows.append(dict(stage=stage, kind=kind, condition=cond, seed=s, run_key=f"r{k:03d}", status=status,
                         total_timesteps=1000, eval_return=ret, eval_episode_length=length,
                         beta=params.get("beta", np.nan), lambda_ref=params.get("lambda_ref", np.nan),
                         tau_energy=params.get("tau_energy", np.nan), tau_distance=params.get("tau_distance", np.nan)))

    for stage in ("validation_coarse", "validation_fine"):
        for beta in (0.02, 0.05, 0.1):
            for lam in (1.0, 2.0):
                for s in range(3):
                    add(stage, "validation", "sdo", s, 19 + 3 * beta + 0.2 * lam + rng.normal(0, 0.4), 300,
                        beta=beta, lambda_ref=lam, tau_energy=1.0, tau_distance=0.5)
    for cond, mu in (("baseline", 20.36), ("ungated", 19.38), ("sdo", 20.35)):
        add("diagnostic", "diagnostic", cond, 0, mu + rng.normal(0, 0.05), 200)
    for s in range(n_formal):
        b = 16.44 + rng.normal(0, 0.07)
        add("formal", "formal", "baseline", s, b, 125.75 + rng.normal(0, 2))
        add("formal", "formal", "sdo", s, b + 0.48 + rng.normal(0, 0.3), 134.6 + rng.normal(0, 1.3))
    runs = pd.DataFrame(rows)
    crow = []
    for r in rows:
        if r["kind"] not in ("diagnostic", "formal"):
            continue
        steps = np.arange(0, 1001, 100)
        base = 9 + (0.3 if r["condition"] == "sdo" else 0.0)
        for m, f in (("train/mimic_return", lambda x: base * (1 - np.exp(-x / 300)) + rng.normal(0, 0.1, x.size)),
                     ("train/sdo_bonus", lambda x: 0.05 * (r["condition"] != "baseline") * (1 - np.exp(-x / 500))),
                     ("train/episode_length", lambda x: 50 + 0.08 * x + rng.normal(0, 2, x.size))):
            for st, v in zip(steps, f(steps.astype(float))):
                crow.append(dict(run_key=r["run_key"], stage=r["stage"], condition=r["condition"], seed=r["seed"],
                                 step=int(st), metric=m, value=float(v)))
    curves = pd.DataFrame(crow)
    sp = []
    for h, (es, el, er) in zip((1, 5, 15, 30), ((0.29, 0.2, 0.3), (0.34, 0.22, 0.42), (0.38, 0.2, 0.55), (0.34, 0.18, 0.55))):
        for e, rho in (("E_SDO", es), ("E_lat", el), ("E_ref", er)):
            sp.append(dict(horizon=h, energy=e, rho=rho, ci_low=rho - 0.03, ci_high=rho + 0.03, n=2000))
    roles = pd.DataFrame([
        dict(role="pretrain", clips=40, windows=90000),
        dict(role="calibration", clips=6, windows=20834),
        dict(role="validation", clips=5, windows=8000),
        dict(role="formal", clips=1, windows=1200),
    ])
    settings = {"ppo": {"total_timesteps": 300_000_000, "num_envs": 2048, "learning_rate": 1e-4},
                "sdo": dict(LOCK, energy_clip=3.0)}
    within = pd.concat([pd.DataFrame(sp).assign(clip=c, rho=lambda d, k=k: d["rho"] - 0.1 * k)
                        for k, c in enumerate(("walk", "run"))], ignore_index=True)
    fc = pd.DataFrame([dict(model="m", split=sp_, horizon=h, forecast=f, mse=0.01 * h * (i + 1))
                       for sp_ in ("unseen", "heldout") for h in (1, 5, 15, 30)
                       for i, f in enumerate(("refined", "coarse", "hold_last", "constant_velocity", "linear"))])
    ps = pd.DataFrame([dict(model="m", reference="walk_turn", role="formal", tau_distance=t, median_d_prior=0.02,
                            median_d_hold_last=0.03, mean_agreement_perfect_tracker=float(np.exp(-0.02 / t)))
                       for t in (0.5, 4.0, 16.0)])
    return StudyTables(runs=runs, curves=curves, spearman=pd.DataFrame(sp), lock=dict(LOCK), roles=roles,
                       settings=settings, spearman_within=within, forecast=fc, prior_sanity=ps)


def test_synth_tables_shape():
    st = synth_tables(1)
    assert set(st.runs["kind"]) == {"validation", "diagnostic", "formal"}
    assert len(st.runs[st.runs["kind"] == "formal"]) == 10
