"""SDVAE Facial Detail: a Blender extension. register()/unregister() only; the Blender layer loads inside them.

Module level stays free of bpy and heavy imports: pytest imports this file while collecting the repository.
"""


def register():
    import bpy

    from . import operators, panels
    from .bridge import dependencies, live, properties

    dependencies.ensure_site_on_path()  # torch installed from the preferences lives in the extension's folder
    for cls in (*properties.classes, *operators.classes, *panels.classes):
        bpy.utils.register_class(cls)
    properties.register_props()
    bpy.types.VIEW3D_MT_mesh_add.append(panels.menu_func_add_mesh)
    live.register_handlers()


def unregister():
    import bpy

    from . import operators, panels
    from .bridge import assets, live, properties

    live.unregister_handlers()
    bpy.types.VIEW3D_MT_mesh_add.remove(panels.menu_func_add_mesh)
    properties.unregister_props()
    for cls in reversed((*properties.classes, *operators.classes, *panels.classes)):
        bpy.utils.unregister_class(cls)
    assets.clear()
