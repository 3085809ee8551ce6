# Agent view only: the policy has one image encoder; the in-hand camera is never rendered.
name: av
label: AV            # how tables and charts name it
policy_cameras: [agentview]
render_cameras: [agentview]
in_hand_source: none
