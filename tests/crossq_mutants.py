"""The deliberate breakages of learner/crossq.py that tests/test_crossq.py is held to: each is applied in turn, the
file's tests run, and the breakage is reported CAUGHT (a test failed, named) or MISSED; the module is restored after
each. Not a test itself (pytest does not collect it); from the repo root:

    JAX_PLATFORMS=cpu .venv/bin/python tests/crossq_mutants.py [NAME ...]
"""

from __future__ import annotations

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOURCE = os.path.join(ROOT, "learner", "crossq.py")
SPLIT = "q, next_q = jnp.split(joint, 2, axis=1)"
ADAMS = "actor_tx, critic_tx = adam(config.actor_lr), adam(config.critic_lr)"
SMOOTHED = "next_actions = jnp.clip(policy.act(state.actor, batch.next_obs) + noise, -1.0, 1.0)"
ACTOR_Q = "q1.apply(first, batch.obs, policy.act(actor_params, batch.obs), train=False)[0]"
BOTH_Q = ("jnp.min(critic.apply({'params': state.critic, 'batch_stats': state.critic_stats}, batch.obs, "
          "policy.act(actor_params, batch.obs), train=False), axis=0)")
SEPARATE = ("\n        q = critic.apply({'params': critic_params, 'batch_stats': state.critic_stats}, batch.obs, "
            "batch.actions, train=True, mutable=['batch_stats'])[0]")

# name: (the text in learner/crossq.py, what it becomes)
BREAKAGES = {
    "Q(s, a) and Q(s', a') swapped after the joint pass": (SPLIT, "next_q, q = jnp.split(joint, 2, axis=1)"),
    "an actor update that does nothing": ("actor=optax.apply_updates(state.actor, updates), actor_opt=actor_opt",
                                          "actor=state.actor, actor_opt=actor_opt"),
    "evaluation mode without the running mean": ("return (x - mean.value) / sigma * scale + bias",
                                                 "return x / sigma * scale + bias"),
    "a gradient through r and d": ("* jax.lax.stop_gradient(r) + jax.lax.stop_gradient(d)", "* r + d"),
    "no target smoothing": (SMOOTHED, SMOOTHED.replace(" + noise", "")),
    "the actor's Adam at b1 = 0.9": (ADAMS, ADAMS.replace("= adam(config.actor", "= optax.adam(config.actor")),
    "the critics' Adam at b1 = 0.9": (ADAMS, ADAMS.replace(", adam(config.critic", ", optax.adam(config.critic")),
    "renormalization before the ReLU": ("h = BatchRenorm(self.renorm)(jax.nn.relu(nn.Dense(size)(h)), train)",
                                        "h = jax.nn.relu(BatchRenorm(self.renorm)(nn.Dense(size)(h), train))"),
    "the actor on min(Q_1, Q_2)": (ACTOR_Q, BOTH_Q),
    "a gradient through the target": ("target = jax.lax.stop_gradient(batch.rewards", "target = (batch.rewards"),
    "the target from Q_1 alone": ("* jnp.min(next_q, axis=0))", "* next_q[0])"),
    "terminations ignored": ("(1.0 - batch.terminations)", "(1.0 + 0.0 * batch.terminations)"),
    "the critic loss without its 1/2": ("return 0.5 * jnp.sum(", "return jnp.sum("),
    "no warm-up": ("warmed_up = steps.value >= c.warmup_steps", "warmed_up = steps.value >= 0"),
    "the running mean's momentum swapped": ("mean.value = m * mean.value + (1.0 - m) *",
                                            "mean.value = (1.0 - m) * mean.value + m *"),
    "the batch's actions as a'": ("jnp.concatenate([batch.actions, next_actions])",
                                  "jnp.concatenate([batch.actions, batch.actions])"),
    "Q(s, a) from a pass of its own": (SPLIT + "  # [2, N] each", SPLIT + SEPARATE),
}


def main(names: list[str]) -> int:
    original = open(SOURCE).read()
    missed = 0
    for name in names or list(BREAKAGES):
        before, after = BREAKAGES[name]
        if original.count(before) != 1:
            raise SystemExit(f"{name}: {before!r} is not once in {SOURCE}")
        with open(SOURCE, "w") as f:
            f.write(original.replace(before, after))
        try:
            result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                                     "tests/test_crossq.py"], cwd=ROOT, capture_output=True, text=True,
                                    env={**os.environ, "JAX_PLATFORMS": "cpu"})
        finally:
            with open(SOURCE, "w") as f:
                f.write(original)
        failed = [line.split("::")[1].split(" ")[0] for line in result.stdout.splitlines()
                  if line.startswith(("FAILED", "ERROR"))]
        missed += not failed
        print(f"{'CAUGHT' if failed else 'MISSED'} {name}: {', '.join(failed)}", flush=True)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
