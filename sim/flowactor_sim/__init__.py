"""flowactor_sim: a simulated ALOHA (gym-aloha's MuJoCo scene) that speaks the real drivers' protocol.

Modules: `wire` (CDR, keys, attachment: every byte on the wire), `scene` (the MuJoCo model, the
gripper mapping, rendering, task reward), `driver` (the Zenoh node: lockstep and real-time modes),
`__main__` (the command line). docs/PROTOCOL.md, section "Simulator", is the contract.
"""
