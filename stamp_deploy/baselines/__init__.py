"""The paper's baselines for heterogeneous collaborative detection (its Table 2 and efficiency figure).

Each is a real implementation over the same agent models, world and metric as STAMP:

* :mod:`.late` — late fusion: every CAV runs its own full model alone; its
  boxes are moved into the ego's frame (with the, possibly noisy, poses) and
  merged with rotated NMS;
* :mod:`.backward` — HEAL-style backward alignment (Lu et al., ICLR 2024): a
  base collaborative model (A1's); every new agent trains only its encoder
  (and a resizer onto the base's feature grid) against the base's frozen
  fusion layer and decoder;
* :mod:`.end_to_end` — end-to-end training: every agent's encoder, one shared
  fusion layer and one decoder trained together with heterogeneous
  collaboration, for ``N`` times the epochs of a single model (the paper's
  ``30 N``), so that every encoder receives the same supervision;
* STAMP itself is :mod:`stamp_deploy.cfa` (a protocol model once, then one
  adapter/reverter pair per agent).

:mod:`.shared` holds what the two intermediate-fusion baselines share (an
encoder writing into the shared feature space, saving and loading what was
trained); :mod:`.roster` the agents of the comparison and their size variants.
The benchmarks that put them side by side are
:mod:`stamp_deploy.evaluate.comparison` (accuracy) and
:mod:`stamp_deploy.evaluate.efficiency` (training cost).
"""
