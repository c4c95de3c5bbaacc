# Walk 2 m forward looking ahead, turn round, and walk back to the start.
# The map frame is the controller's gait frame at start (odometry only until localization exists).
schema: keizoku.mission/1
name: walk_to_goal
description: walk 2 m forward while looking ahead, then walk back to the start
scene: flat
max_seconds: 120
root:
  type: fall_guard
  name: walk_to_goal
  child:
    type: sequence
    name: forward_then_turn
    children:
      - type: parallel
        name: walk_forward_looking
        policy: selected
        selected: [walk_forward]
        children:
          - type: skill
            skill: walk
            name: walk_forward
            params: {goal: [2.0, 0.0, 0.0]}
          - type: skill
            skill: look_at
            name: look_ahead
            params: {target: [4.0, 0.0, 1.2], hold: true}
      - type: skill
        skill: walk
        name: turn_back
        params: {goal: [2.0, 0.0, 3.14159]}
      - type: skill
        skill: walk
        name: walk_back
        params: {goal: [0.0, 0.0, 3.14159]}
