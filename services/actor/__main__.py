"""python -m services.actor: an actor (or, with --evaluate, the evaluator) on a Zenoh network."""

import sys

from facefind_common import bus
from facefind_common.capture import format_persons, parse_persons

from .actor import Actor, build_env, install_stop_handlers, parse_args
from .evaluator import Evaluator


def main(argv=None) -> int:
    cfg, args = parse_args(argv)
    with bus.open_session(cfg.mode, connect=cfg.connect) as session:
        if args.evaluate:
            env = build_env(cfg.rig, "corridor" if cfg.env == "corridor" else "replay", cfg.dataset,
                            args.eval_persons or cfg.persons)
            persons = parse_persons(args.eval_persons or cfg.persons)
            service = Evaluator(session, cfg.rig, env, eval_every=args.eval_every, episodes=args.episodes,
                                component=cfg.actor_id, persons=format_persons(persons),
                                held_out=args.eval_persons is not None
                                and not set(persons) & set(parse_persons(cfg.persons)),
                                best_dir=args.best_dir)
        else:
            service = Actor(cfg, session)
        install_stop_handlers(service.stop)
        try:
            service.run()
        finally:
            service.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
