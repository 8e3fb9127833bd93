description: "Study exp. 5: exp2 (restricted areas) with machine failures (MTBF 270 s, MTTR 30 s, Erlang k=2)"
line:
  steps: 3
  machines_per_step: 2
  failures: {enabled: true, mtbf: 270, mttr: 30, erlang_k: 2}
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Conveyor_Out]}
