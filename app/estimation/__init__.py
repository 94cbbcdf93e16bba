"""The estimator: hypotheses -> alignment -> rating -> pruning -> exact re-rating -> ICP -> turns
-> confidence, for one object in one frame (`estimator`, `stages`), configured by `config`."""
