description: "Single-agent reference: 3x2 line, one loader serving every station"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Conveyor_Out]}
