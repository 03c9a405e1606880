"""Environment demo: one top-down PNG per stage and a short GIF of a random rollout.

    python -m benchmarks.demo_env [--out results/demo] [--stage 4] [--steps 80] [--backend pybullet]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from PIL import Image

from tb3nav.envs.nav_env import TurtleBot3NavEnv
from tb3nav.envs.render import save_gif
from tb3nav.envs.stages import known_stages


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/demo", help="output folder")
    parser.add_argument("--stage", default="4", help="stage of the GIF rollout")
    parser.add_argument("--steps", type=int, default=80, help="steps of the GIF rollout")
    parser.add_argument("--beams", type=int, default=360)
    parser.add_argument("--backend", default="pybullet", choices=["pybullet", "tensor"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    for stage in known_stages():
        env = TurtleBot3NavEnv(stage=stage, num_robots=1, beams=args.beams, backend=args.backend, seed=args.seed)
        env.reset()
        Image.fromarray(env.render()).save(out / f"stage{stage}.png")
        env.close()

    env = TurtleBot3NavEnv(stage=args.stage, num_robots=1, beams=args.beams, backend=args.backend, seed=args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    td = env.reset()
    frames = [env.render()]
    outcomes = {"success": 0, "collision": 0, "timeout": 0}
    for _ in range(args.steps):
        # Random exploration biased forward so the robot visibly drives: v ~ U[0.5, 1], w ~ U[-1, 1].
        u = torch.rand(1, 2, generator=generator)
        action = torch.stack([0.5 + 0.5 * u[:, 0], 2 * u[:, 1] - 1], dim=-1)
        stepped, td = env.step_and_maybe_reset(td.set("action", action))
        for key in outcomes:
            outcomes[key] += int(stepped["next", key].sum())
        frames.append(env.render())
    save_gif(frames, out / f"random_rollout_stage{args.stage}.gif")
    env.close()
    print(f"wrote {len(known_stages())} stage pictures and a {len(frames)}-frame GIF to {out} (outcomes: {outcomes})")


if __name__ == "__main__":
    main()
