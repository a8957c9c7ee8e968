"""python -m services.actor: an actor (or, with --evaluate, the evaluator) on a Zenoh network."""

import sys

from facefind_common.envs.capture import format_persons, parse_persons
from facefind_common.envs.dataset import DatasetError
from facefind_common.runtime.actor import Actor, build_env, install_stop_handlers, parse_args
from facefind_common.transport import bus
from facefind_common.utils.cliargs import guarded_main
from services.actor.evaluator import Evaluator

PROG = "python -m services.actor"


def main(argv=None) -> int:
    cfg, args = parse_args(argv)
    eval_persons = args.eval_persons or cfg.persons
    try:  # the env (and its capture) before the session: a bad capture is the user's to fix, not a retry
        if args.evaluate:
            env = build_env(cfg.rig, "corridor" if cfg.env == "corridor" else "replay", cfg.dataset, eval_persons,
                            args.eval_variant)
        else:
            env = build_env(cfg.rig, cfg.env, cfg.dataset, cfg.persons, augment=args.augment,
                            randomise=args.randomise)
    except DatasetError as e:
        print(f"{PROG}: error: argument --dataset: {e}", file=sys.stderr)
        return 2
    with bus.open_session(cfg.mode, connect=cfg.connect, role="evaluator" if args.evaluate else "actor") as session:
        if args.evaluate:
            persons = parse_persons(eval_persons)
            scenes = getattr(getattr(env.unwrapped, "world", None), "scenes", None)  # labels the variant(s)
            service = Evaluator(session, cfg.rig, env, eval_every=args.eval_every, episodes=args.episodes,
                                component=cfg.actor_id, persons=format_persons(persons),
                                held_out=args.eval_persons is not None
                                and not set(persons) & set(parse_persons(cfg.persons)),
                                best_dir=args.best_dir, progress_every=cfg.progress_every, device=cfg.device,
                                variants=format_persons({s.get("variant", 0) for s in scenes}) if scenes else None)
            if cfg.weights:  # a fixed checkpoint (or pretrained:ptz): evaluate it once, then follow the bus
                service.policy.load_file(cfg.weights)
                service.evaluate_now()
        else:
            service = Actor(cfg, session, env=env)
        install_stop_handlers(service.stop)
        try:
            service.run()
        finally:
            service.close()
    return 0


if __name__ == "__main__":
    sys.exit(guarded_main(PROG, main))
