<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS transports for camera images and point clouds between processes on one host:
     a 64 MiB shared-memory segment (the default 512 KiB one cannot hold a LiDAR sweep, so
     large best-effort samples fall back to fragmented UDP and get lost) and UDPv4 for
     discovery and other hosts. Use it in every process of the graph:
       export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_large_data.xml
       export RMW_FASTRTPS_USE_QOS_FROM_XML=1 -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>oebevseg_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <port_queue_capacity>1024</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>oebevseg_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="oebevseg_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>oebevseg_shm</transport_id>
        <transport_id>oebevseg_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <!-- Readers and writers allocate each sample's buffer as it comes and free it once taken
       (DYNAMIC), rather than keeping a pool grown to the largest sample ever seen: one huge
       cloud must not leave the process that much bigger for good. rmw_fastrtps applies
       these only with RMW_FASTRTPS_USE_QOS_FROM_XML=1, which oebevseg_ros/dds.py sets with
       this file; the ROS QoS of each topic still apply. -->
  <data_reader profile_name="oebevseg_reader" is_default_profile="true">
    <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
  </data_reader>
  <data_writer profile_name="oebevseg_writer" is_default_profile="true">
    <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
  </data_writer>
</profiles>
