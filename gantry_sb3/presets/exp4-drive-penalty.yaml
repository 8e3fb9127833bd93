description: "Study exp. 4: exp3 plus the consecutive-drive penalty (-1)"
line:
  steps: 3
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_D]}
    - {area: [Station_C, Conveyor_Out]}
env:
  episode_minutes: 20
  restrictions: {enabled: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]}
  rewards: {function: graduated, drive_penalty: consecutive}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
  epsilon_decay: 0.99311
training:
  episodes: 2500
