"""Speed and output effect of the spec switches that change the numerics.

Builds a policy from a preset (random weights, or the weights of a saved model with ``--model``),
then the same policy with the switches applied (``place.query_rotation=features``,
``pick.pad_to_square=false`` by default; any ``--switch key=value``), loads the same weights
into both, and compares them on simulator observations (put-block-in-bowl resets): per head the
forward time, the relative L2 difference and the correlation of the logits, how often the argmax
(pixel and rotation) agrees and the mean pixel distance between the two argmaxes. Prints one
JSON line per head.

    python bench/bench_switches.py --preset cliport --episodes 4
    python bench/bench_switches.py --model runs/cliport/checkpoints/best --episodes 20
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from _machine import cpu_name

DEFAULT_SWITCHES = ["place.query_rotation=features", "pick.pad_to_square=false"]


def observations(task: str, episodes: int, seed0: int):
    from cliport.envs import make, policy_input

    env = make(task, "train")
    try:
        for seed in range(seed0, seed0 + episodes):
            obs, info = env.reset(seed=seed)
            yield torch.from_numpy(policy_input(obs))[None], info["lang_goal"]
    finally:
        env.close()


def compare(a: torch.Tensor, b: torch.Tensor) -> dict:
    a, b = a.flatten().double(), b.flatten().double()
    ia, ib = int(a.argmax()), int(b.argmax())
    return {"rel_l2": float((a - b).norm() / a.norm().clamp_min(1e-12)),
            "corr": float(torch.corrcoef(torch.stack([a, b]))[0, 1]), "argmax": (ia, ib)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="cliport")
    parser.add_argument("--model", help="a saved model folder (cliport.save / a checkpoint) instead of random weights")
    parser.add_argument("--switch", action="append", help="dotted override that changes the numerics (repeatable)")
    parser.add_argument("--task", default="put-block-in-bowl-seen-colors")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    import cliport
    from cliport.specs import load_spec, without_pretrained

    switches = args.switch or DEFAULT_SWITCHES
    torch.manual_seed(0)
    if args.model:  # the switches change no parameter, so the saved weights fit both
        exact, switched = cliport.load(args.model), cliport.load(args.model, overrides=switches)
    else:
        spec = without_pretrained(load_spec(args.preset))
        exact, switched = cliport.create_policy(spec), cliport.create_policy(load_spec(spec, switches))
        switched.load_state_dict(exact.state_dict())
    exact.eval(), switched.eval()

    rows = {"pick": [], "place": []}
    times = {("pick", "exact"): [], ("pick", "switched"): [], ("place", "exact"): [], ("place", "switched"): []}
    with torch.no_grad():
        for image, lang in observations(args.task, args.episodes, args.seed0):
            goal = [lang] if exact.goal_kind == "language" else (image if exact.goal_kind == "image" else None)
            outs = {}
            for name, policy in (("exact", exact), ("switched", switched)):
                start = time.perf_counter()
                pick = policy.pick(image, goal)
                times[("pick", name)].append(time.perf_counter() - start)
                outs[("pick", name)] = pick
            # both place heads at the exact pick's argmax, so that only the switch differs
            flat = int(outs[("pick", "exact")].flatten().argmax())
            w = image.shape[-1]
            pivot = torch.tensor([[flat // w, flat % w]])
            for name, policy in (("exact", exact), ("switched", switched)):
                start = time.perf_counter()
                outs[("place", name)] = policy.place(image, goal, pivot=pivot)
                times[("place", name)].append(time.perf_counter() - start)
            for head in ("pick", "place"):
                logits = outs[(head, "exact")]
                r, h, w_ = logits.shape[1:]
                c = compare(logits, outs[(head, "switched")])
                (ra, ua, va), (rb, ub, vb) = (np.unravel_index(i, (r, h, w_)) for i in c.pop("argmax"))
                c["argmax_agrees"] = bool((ra, ua, va) == (rb, ub, vb))
                c["argmax_pixel_distance"] = float(np.hypot(int(ua) - int(ub), int(va) - int(vb)))
                rows[head].append(c)
    for head, items in rows.items():
        print(json.dumps({
            "bench": "switches", "head": head, "preset": args.preset if not args.model else args.model,
            "switches": switches, "weights": "saved" if args.model else "random", "episodes": len(items),
            "seconds_exact": statistics.median(times[(head, "exact")]),
            "seconds_switched": statistics.median(times[(head, "switched")]),
            "rel_l2_mean": statistics.mean(i["rel_l2"] for i in items),
            "corr_mean": statistics.mean(i["corr"] for i in items),
            "argmax_agreement": sum(i["argmax_agrees"] for i in items) / len(items),
            "argmax_pixel_distance_mean": statistics.mean(i["argmax_pixel_distance"] for i in items),
            "threads": torch.get_num_threads(), "device": cpu_name(),
            "torch": torch.__version__, "cliport": cliport.__version__,
        }), flush=True)


if __name__ == "__main__":
    main()
