<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for camera images on one machine. The default shared-memory segment
  (512 kB) is smaller than one 640x480 rgb8 image (900 kB), so Fast DDS falls back to UDP
  fragments, and under best-effort (sensor-data) QoS losing any fragment loses the frame:
  most frames never arrive. A 32 MB segment carries whole frames through shared memory.
  quickseg_ros nodes use this file unless FASTRTPS_DEFAULT_PROFILES_FILE names another.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>quickseg_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>quickseg_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="quickseg_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>quickseg_shm</transport_id>
        <transport_id>quickseg_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
