"""Many targets (issue 18): the track as the unit of state, association without ids, GOSPA,
pursuers assigned by the uncertainty they remove.

Built beside the single-target path, which stays the default: a scenario with one
`[target]` runs exactly as before, and this layer given that scenario reproduces the
single-target tracker's estimates bit for bit (tests/test_multi_bank.py).

Modules (each imports only downward: the vocabulary, the measurement model, the estimators):

* `world`: the targets' truth ([[targets]]: a path, an emission period, a life span, an id
  or not) and the mobiles;
* `measurement`: missed detections and false TOAs per receiver, keyed draws;
* `gospa`: GOSPA (p = 2, alpha = 2, Stone Soup's definition), swaps, cardinality;
* `toalik`: the association likelihood of one TOA given a track, the emission offset
  integrated out;
* `tracks`, `associate`, `birth`, `bank`: the tracker bank and its roles (predictor and
  updater wrapping the single-target tracker, data associator, initiator, deleter);
* `static`: the MATLAB-style baseline (per-scan static fusion of one-TOA-per-receiver
  tuples, then GNN on positions);
* `pursuit`: mobiles assigned to targets by intercept time and Fisher information;
* `simulator`: the offline closed loop and its JSON.
"""
