description: "Study exp. 1: 3x2 line, two loaders, both reach every work station"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_A, Conveyor_Out]}
