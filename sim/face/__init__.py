"""The simulator's own face: a mesh, identities and a nonlinear articulation of its own.

Nothing here comes from ``fitting/``'s rig: the topology (a lofted head surface with a
lip slit and inner lip folds, eyeballs, lid shells, teeth, tongue and a mouth cavity), the
identity generator and the mapping from ARKit-52 weights to vertex positions are the
simulator's, so the labeller meets a face it does not contain. Modules, in data-flow order:

- :mod:`sim.face.regions`: the material labels (the renderer's albedo classes);
- :mod:`sim.face.identity`: seeded identities (proportions, age, Monk skin tone, facial
  hair, glasses, asymmetry) and their palettes;
- :mod:`sim.face.mesh`: the parts and their topology for one identity;
- :mod:`sim.face.eyes`: eyeballs that rotate with gaze and lid shells that follow it;
- :mod:`sim.face.articulation`: weights -> vertices (hinged jaw, lips, cheeks, correctives);
- :mod:`sim.face.model`: :class:`SimFace`, what the renderer and the truth sidecar use.
"""
