"""bpy-free core: physics (Hapke-Shepard), readers, SSMC library, fitting. Never imports bpy."""
