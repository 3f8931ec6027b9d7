"""Whole-graph runs: all nodes in one executor (`bringup`), closed-loop evaluation over DDS (`ros_eval`)."""
