"""Command-line tools of memonav_jax, each run from the repository root as a module:

    python -m tools.bench_env        env-step throughput per render backend
    python -m tools.bench_pieces     the pieces of an env-step of training, each timed alone
    python -m tools.bench_parts      the parts of one BC and one PPO update, each timed alone
    python -m tools.bench_train      whole training updates: env-steps/s and model FLOP/s
    python -m tools.make_episodes    episode datasets (JSON) for generated houses
    python -m tools.model_summary    parameter counts of an agent variant
    python -m tools.plot_curves      training curves of a run directory
    python -m tools.plot_episode     pictures of evaluated episodes
    python -m tools.show_scene       drawings of scenes
    python -m tools.sweep_forgetting evaluation over forgetting fractions

The benchmarks share `tools.timing` (compile seconds, seconds per call, progress lines).
"""
