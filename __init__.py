# Extension root (Blender 4.2+ extensions format): Blender imports this file as the add-on's package,
# e.g. `bl_ext.user_default.ssmc_terrain`. The real package is `ssmc_addon/` beside it, so the repo
# and the installed zip have the same layout (see README, "Developer notes"). Keep this file thin.
from .ssmc_addon import register, unregister  # noqa: F401
