"""SDFormat models of apc_drake (the hexarotor with its tool, the wall) and their
``package.xml``, shipped as package data: in the repository this is the top-level
``models/`` folder, installed it is ``apc_drake.models``.  Found through
:func:`apc_drake.hexarotor.plant.models_dir`."""
