"""Neural parts shared by the learned adapters (MetaAvatar, its ablations, LVD, ...).

Each module is one concept: `siren` (sine layers, SIREN init, functional forward with given
weights), `encoding` (NeRF positional encoding), `mlp` (plain MLPs), `pose` (pose inputs:
relative-rotation quaternions, hierarchical pose encoder), `hypernetwork`, `sdf_loss` (IGR /
SIREN loss), `reptile` (Reptile and MetaAvatar's modified Reptile), `skinning` (inverse and
forward skinning networks) and `extraction` (SDF -> mesh). Everything runs on any torch device;
nothing here calls ``.cuda()``.
"""
