"""The Blender side of SSSR: plan a scene's passes and render them to multilayer EXRs.

Used by the operators and the batch, through ``job``. It imports bpy (and OpenEXR, lazily, for the
header rewrite) but never ``core``: the job glues the two halves. The contract with the core, the
pass list, header attributes and glossy split, is docs/conventions.md.

One module per concern, in the order a render meets them:

``objects``    the view layer SSSR renders and the objects it shows
``nodes``      walking shader node trees: active output, the shaders behind a socket, input values
``materials``  what each material can reflect, whether it emits, what drives its roughness
``motion``     whether the camera or an object moves or deforms (the Vector pass)
``world``      the world colour (environment fallback) and how much sky the camera sees
``plan``       ``inspect_scene``: the passes a scene needs, each with a reason (``ScenePlan``)
``setup``      the scene changes for the pass render, each recorded for its exact undo
``exr``        the EXR header attributes for the camera, and the rewrite that adds them
``export``     ``render_frames``: the render loop, one EXR per frame; ``expected_resolution``
``blend``      ``open_blend``: open a .blend for batch use
``errors``     ``RenderSetupError`` and ``NothingToReflect``, one-sentence user errors
"""
