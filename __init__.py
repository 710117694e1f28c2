# Extension root (Blender 4.2+ extensions format): Blender imports this file as the add-on's package,
# e.g. `bl_ext.user_default.ssmc_terrain`. The real package is `ssmc_addon/` beside it, so the repo
# and the installed zip have the same layout (see README, "Developer notes"). Keep this file thin.
# pytest imports it too, as a plain module with no package when the checkout's folder name is not a
# Python identifier (a clone named ssmc-terrain): there is nothing to re-export then.
if __package__:
    from .ssmc_addon import register, unregister  # noqa: F401
