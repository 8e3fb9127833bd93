description: "Two products on the study's 3x2 restricted line: P1 visits every step, P2 (40% of a seeded mix) only steps 1-2"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Conveyor_Out]}
  products:
    - {name: P1, route: [1, 2, 3], share: 0.6}
    - {name: P2, route: [1, 2], processing_times: [12, 8], share: 0.4}
env:
  episode_minutes: 20
  restrictions: {enabled: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
