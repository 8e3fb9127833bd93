description: "Three loaders on a 4x2 line; neighbouring work areas share one work step (C/D, E/F)"
line:
  steps: 4
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Station_F]}
    - {area: [Station_E, Conveyor_Out]}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
