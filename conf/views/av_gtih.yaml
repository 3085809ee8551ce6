# Agent view + the real (rendered) in-hand view.
name: av_gtih
label: AV+GT-IH            # how tables and charts name it
policy_cameras: [agentview, robot0_eye_in_hand]
render_cameras: [agentview, robot0_eye_in_hand]
in_hand_source: render
