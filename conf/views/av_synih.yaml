# Agent view + the in-hand view synthesized from the agent view and T_AV->IH. The env does not
# render the in-hand camera; the NVS transform writes the image the policy reads. The policy is the
# same one trained for av_gtih.
name: av_synih
label: AV+Syn-IH            # how tables and charts name it
policy_cameras: [agentview, robot0_eye_in_hand]
render_cameras: [agentview]
in_hand_source: nvs
