description: "Study exp. 2: 3x2 line, restricted work areas (loader 1 Conveyor_In..Station_D, loader 2 Station_C..Conveyor_Out)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Conveyor_Out]}
