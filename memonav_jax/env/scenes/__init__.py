"""Scenes: fixed-size box arrays (`scene.py`) and where they come from.

* `procedural.py` (+ `layout.py` floor plans, `furnishing.py` furniture): seeded houses, splits by
  id, the on-disk bank cache.  Its public API is re-exported here (`scenes.load_bank`, ...).
* `simple.py`: a walled room with obstacles (tests, the trivial learning scene).
* `occupancy.py`: agent-centre free cells of a box scene, the navigable region.
* `mjcf.py`: a user's own MJCF scene.
"""

from memonav_jax.env.scenes.procedural import (  # noqa: F401
    GENERATOR_VERSION,
    MIN_NUM_BOXES,
    SPLIT_PERIOD,
    SPLIT_RANGES,
    SPLITS,
    HouseConfig,
    bank_cache_path,
    build_house,
    default_cache_dir,
    default_config,
    free_fraction,
    generate_bank,
    generate_house,
    generate_scene,
    house_is_valid,
    house_rng,
    load_bank,
    max_rooms_for,
    room_colours,
    room_free_fraction,
    scene_ids,
    split_of,
)
