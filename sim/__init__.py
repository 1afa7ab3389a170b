"""The synthetic world (``vpr-sim``): a procedural street grid rendered with Embree.

Places are revisited under other light (day, dawn, night, fog), seasons and viewpoints (forward, left,
down cameras), with exact labels and sensor-like depth, written in our format (``docs/formats.md``).

Modules: ``config`` (dataclasses, presets), ``engine`` (ray engines), ``geometry`` (primitive
instancing), ``world`` (the street layout and what changes between drives), ``route`` (route and
camera poses), ``render`` (shading, labels, depth sensor), ``generate`` (parallel dataset writer),
``contact`` (contact sheet), ``cli`` (``vpr-sim``).
"""
