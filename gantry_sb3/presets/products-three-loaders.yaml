description: "Three loaders on the 4x2 line, two products in the cycle A, A, B; B skips step 1; Station_C and Station_G take only A, Station_D and Station_H only B"
line:
  steps: 4
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Station_F]}
    - {area: [Station_E, Conveyor_Out]}
  products:
    - {name: A, route: [1, 2, 3, 4]}
    - {name: B, route: [2, 3, 4], processing_times: [12, 8, 10]}
  product_sequence: [A, A, B]
  accepts:
    Station_C: [A]
    Station_D: [B]
    Station_G: [A]
    Station_H: [B]
# The rule-anchored learner (docs/results-lines.md): here the study's DQN lost to FIFO on all 3
# seeds (best 136.0, 122.0, 143.5 vs 153.5; two finals stalled at 0.5-1.0/h), these options
# validated at FIFO's 153.5 on all 3, finals equal (docs/results-products.md).
env:
  rule_hint: [fifo, heuristic]
agent:
  defaults: study  # the fields below on the study's defaults, as its figures were measured
  guide_rule: auto
  pretrain_steps: 2000
  margin_loss_weight: 1.0
  margin_loss_final: 1.0
  keep_demonstrations: true
  rule_share: 0.5
