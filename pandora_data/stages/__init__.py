"""The per-song stages, one module each, in data-flow order (:data:`STAGE_ORDER`)."""

STAGE_ORDER: tuple[str, ...] = ("fetch", "track", "calibrate", "depth", "align", "retarget")
