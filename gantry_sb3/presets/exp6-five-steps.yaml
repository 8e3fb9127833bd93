description: "Study exp. 6: 5x2 line, work areas split at Station_E/F (six work stations each)"
line:
  steps: 5
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_E, Conveyor_Out]}
env:
  episode_minutes: 20
  # The rules its figures were measured with (docs/results.md): the study's 1-11 and our 13;
  # the study does not say whether its exp. 6 used rule 12 (on by default)
  restrictions: {enabled: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13]}
agent:
  defaults: study  # the study's DQN, which this preset's figures are of
  epsilon_decay: 0.99311
training:
  episodes: 2500
