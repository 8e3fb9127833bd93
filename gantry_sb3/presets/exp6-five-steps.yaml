description: "Study exp. 6: 5x2 line, work areas split at Station_E/F (six work stations each)"
line:
  steps: 5
  machines_per_step: 2
  loaders:
    - {area: [Conveyor_In, Station_F]}
    - {area: [Station_E, Conveyor_Out]}
env:
  episode_minutes: 20
agent:
  epsilon_decay: 0.99311
training:
  episodes: 2500
