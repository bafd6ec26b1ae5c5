<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>nac_ros</name>
  <version>0.1.0</version>
  <description>Learning to drive from imperfect demonstrations with Normalized Actor-Critic (Gao et al., ICML 2018): PyBullet track sim, NAC and baselines, rosbag2 training, ROS 2 nodes.</description>
  <maintainer email="dev@nac-ros.invalid">nac_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- PyPI-only dependencies (see requirements.txt): torch, pybullet, gymnasium, rosbags, numpy, tqdm, matplotlib -->
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
