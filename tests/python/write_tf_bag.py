"""A small ROS 1 bag written by an independent writer (rosbags) for tests/import_rosbag.rs:
the IMU's mount on /tf_static through a chain (base_link -> mast -> imu_link), the antenna's
on /tf (constant) beside a moving laser, 10 s of a still IMU (one message damaged), fixes and
odometry."""
import sys, math
import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys import get_types_from_msg
ts = get_typestore(Stores.ROS1_NOETIC)
# tf2_msgs is not in rosbags' Noetic store: its one-line definition.
ts.register(get_types_from_msg('geometry_msgs/TransformStamped[] transforms', 'tf2_msgs/msg/TFMessage'))
T = ts.types
def hdr(t, frame, seq=0):
    return T['std_msgs/msg/Header'](seq=seq, stamp=T['builtin_interfaces/msg/Time'](sec=int(t), nanosec=int((t % 1) * 1e9)), frame_id=frame)
def q(x, y, z, w): return T['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w)
def v(x, y, z): return T['geometry_msgs/msg/Vector3'](x=x, y=y, z=z)
t0 = 1700000000.0
s = math.sqrt(0.5)
with Writer(sys.argv[1]) as w:
    tf = w.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=ts)
    imu = w.add_connection('/imu', 'sensor_msgs/msg/Imu', typestore=ts)
    fix = w.add_connection('/gps/fix', 'sensor_msgs/msg/NavSatFix', typestore=ts)
    odo = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=ts)
    st = lambda child, tr, rot: T['geometry_msgs/msg/TransformStamped'](header=hdr(t0, 'base_link'), child_frame_id=child, transform=T['geometry_msgs/msg/Transform'](translation=tr, rotation=rot))
    dyn = w.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=ts)
    # The IMU through a chain on /tf_static (base_link -> mast -> imu_link)...
    msg = T['tf2_msgs/msg/TFMessage'](transforms=[st('mast', v(0.2, 0.0, 0.0), q(0.0, 0.0, 0.0, 1.0)), T['geometry_msgs/msg/TransformStamped'](header=hdr(t0, 'mast'), child_frame_id='imu_link', transform=T['geometry_msgs/msg/Transform'](translation=v(0.0, 0.0, 0.1), rotation=q(0.0, 0.0, s, s)))])
    w.write(tf, int(t0 * 1e9), ts.serialize_ros1(msg, 'tf2_msgs/msg/TFMessage'))
    # ...the antenna on /tf, constant; a tilting laser on /tf, moving (not a mount).
    for k in range(10):
        a = 0.1 * k
        msg = T['tf2_msgs/msg/TFMessage'](transforms=[st('gps', v(-0.3, 0.0, 0.8), q(0.0, 0.0, 0.0, 1.0)), st('laser', v(0.0, 0.0, 0.5), q(0.0, math.sin(a / 2), 0.0, math.cos(a / 2)))])
        w.write(dyn, int((t0 + k) * 1e9), ts.serialize_ros1(msg, 'tf2_msgs/msg/TFMessage'))
    for k in range(200):
        t = t0 + k * 0.05
        cov9 = np.zeros(9)
        m = T['sensor_msgs/msg/Imu'](header=hdr(t, 'imu_link', k), orientation=q(0.0, 0.0, s, s), orientation_covariance=np.diag([0.001] * 3).ravel(), angular_velocity=v(0.0, 0.0, 0.0), angular_velocity_covariance=cov9, linear_acceleration=v(0.0, 0.0, 9.81), linear_acceleration_covariance=cov9)
        w.write(imu, int(t * 1e9), ts.serialize_ros1(m, 'sensor_msgs/msg/Imu'))
        if k == 100:
            # One damaged message: too short for its type.
            w.write(imu, int(t * 1e9) + 1, b'\x01\x02\x03')
        if k % 5 == 0:
            st_ = T['sensor_msgs/msg/NavSatStatus'](status=0, service=1)
            f = T['sensor_msgs/msg/NavSatFix'](header=hdr(t, 'gps', k), status=st_, latitude=45.0, longitude=7.0, altitude=300.0, position_covariance=np.diag([1.0, 1.0, 4.0]).ravel(), position_covariance_type=2)
            w.write(fix, int(t * 1e9), ts.serialize_ros1(f, 'sensor_msgs/msg/NavSatFix'))
            pose = T['geometry_msgs/msg/PoseWithCovariance'](pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=0.0), orientation=q(0.0, 0.0, 0.0, 1.0)), covariance=np.zeros(36))
            tw = T['geometry_msgs/msg/TwistWithCovariance'](twist=T['geometry_msgs/msg/Twist'](linear=v(0.0, 0.0, 0.0), angular=v(0.0, 0.0, 0.0)), covariance=np.zeros(36))
            o = T['nav_msgs/msg/Odometry'](header=hdr(t, 'odom', k), child_frame_id='base_link', pose=pose, twist=tw)
            w.write(odo, int(t * 1e9), ts.serialize_ros1(o, 'nav_msgs/msg/Odometry'))
