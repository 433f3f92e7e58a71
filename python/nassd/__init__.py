"""nassd: normal-assisted multi-view stereo — depth and surface normals from posed images.

The pipeline on top of the fused ops of :mod:`nassd_ext`, in floors; a module imports only from
its own floor and those below (conventions: DESIGN.md §2, layout: DESIGN.md §1):

- ``runtime``: devices, precision, atomic files, progress, run logs;
- ``models`` (the networks of the paper; ``models.lean``: the memory-lean autograd nodes) and
  ``data`` (readers, samples, augmentation; ``data.synthetic``: the built-in scenes);
- ``pictures``: figures;
- ``evaluation``: metrics, scoring a model;
- ``mvs`` (reconstruction from photos, its maps scored) and ``training`` (settings, losses, the
  loop, checkpoints, the demo);
- ``commands``: the command line's fronts, assembled by ``cli``.
"""
__version__ = "0.1.0"
