"""A ROS 2 node that drives a TurtleBot3 with a policy exported by tb3nav-export (docs/deploy.md). Not run in
tb3nav's CI: ROS 2 does not install there; every tb3nav call in it is tested."""

import math
import sys
import rclpy
import torch
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import LaserScan

from tb3nav.envs.laserscan import laserscan_to_ranges
from tb3nav.envs.observation import goal_polar
from tb3nav.platform.exported import PolicyController


class PolicyNode(Node):
    def __init__(self, policy: str, goal: tuple[float, float]):
        super().__init__("tb3nav_policy")
        self.controller = PolicyController(policy)
        self.manifest = self.controller.policy.manifest
        self.goal = torch.tensor([goal], dtype=torch.float64)
        self.ranges = self.pose = None
        self.create_subscription(LaserScan, "/scan", self.on_scan, 10)
        self.create_subscription(Odometry, "/odom", self.on_odom, 10)
        self.cmd_vel = self.create_publisher(Twist, "/cmd_vel", 10)
        self.create_timer(self.manifest["speeds"]["control_period_s"], self.on_timer)  # 0.15 s: 6.67 Hz

    def on_scan(self, msg: LaserScan):
        lidar = self.manifest["lidar"]
        self.ranges = laserscan_to_ranges(msg.ranges, msg.angle_min, msg.angle_increment, msg.range_min,
                                          msg.range_max, beams=lidar["beams"], beam_layout=lidar["beam_layout"])

    def on_odom(self, msg: Odometry):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        self.pose = torch.tensor([[p.x, p.y, yaw]], dtype=torch.float64)

    def on_timer(self):
        if self.ranges is None or self.pose is None:
            return
        goal = goal_polar(self.pose, self.goal).float()
        linear, angular = self.controller.step(torch.from_numpy(self.ranges)[None], goal)[0]
        twist = Twist()
        twist.linear.x, twist.angular.z = float(linear), float(angular)
        self.cmd_vel.publish(twist)


def main():
    """``python ros2_node.py <policy.onnx> <goal x> <goal y>``: the goal in metres in the /odom frame."""
    policy, x, y = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    rclpy.init()
    rclpy.spin(PolicyNode(policy, goal=(x, y)))


if __name__ == "__main__":
    main()
