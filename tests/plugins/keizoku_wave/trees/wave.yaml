# A mission using the plugin's skill next to built-in ones.
schema: keizoku.mission/1
name: wave_hello
description: wave the right hand while looking at it, then stand
scene: flat
max_seconds: 30
root:
  type: sequence
  name: hello
  children:
    - type: parallel
      name: wave_and_look
      policy: selected
      selected: [wave]
      children:
        - {type: skill, skill: wave, name: wave, params: {cycles: 1, period: 1.6}}
        - {type: skill, skill: look_at, name: look_at_hand, params: {target: [0.6, -0.3, 1.2], hold: true}}
    - {type: skill, skill: stand, name: rest, params: {duration: 0.3}}
