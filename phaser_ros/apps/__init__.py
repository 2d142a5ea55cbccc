"""The applications behind ``phaser-ros <command>``: thin command modules.

reproduce  the paper's two experiments offline (:mod:`.reproduce`)
demo       the closed-loop demo over ROS 2 (:mod:`.demo`)
identify   identify an actuator and write a controller YAML (:mod:`.identify`)
compare    every compensator on one plant, nominal and changed (:mod:`.compare`)
bench      benchmarks of the loop over ROS 2 and of the core (:mod:`.bench`)

Each imports the numerical core (:mod:`phaser_ros.core`), the ROS layer
(:mod:`phaser_ros.ros`, :mod:`phaser_ros.nodes`) and the bag tools
(:mod:`phaser_ros.bag`), never another application.
"""
