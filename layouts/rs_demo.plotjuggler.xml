<?xml version='1.0' encoding='UTF-8'?>
<!-- rs_estimator demo (rs-demo / make demo): PlotJuggler 3.x, ROS 2 Topic Subscriber.
     Series names follow PlotJuggler's ROS parser: sensor_msgs/JointState as
     <topic>/<name>/position, DiagnosticArray as <topic>/<hardware_id>/<status>/<key>. -->
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="rs_estimator demo" containers="1">
   <Container>
    <DockSplitter orientation="-" count="5" sizes="0.200000;0.200000;0.200000;0.200000;0.200000">
     <DockArea name="position [m]: estimates ±3σ against the truth">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0.000000" right="20.000000" top="1.000000" bottom="0.000000"/>
       <limitY/>
       <curve name="/target/ground_truth/position/position" color="#2ca02c"/>
       <curve name="/rs_estimator/plot/position/position" color="#1f77b4"/>
       <curve name="/rs_estimator/plot/position.lower/position" color="#aec7e8"/>
       <curve name="/rs_estimator/plot/position.upper/position" color="#aec7e8"/>
       <curve name="/kf_estimator/plot/position/position" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="velocity [m/s]: estimates ±3σ against the truth">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0.000000" right="20.000000" top="1.000000" bottom="0.000000"/>
       <limitY/>
       <curve name="/target/ground_truth/velocity/position" color="#2ca02c"/>
       <curve name="/rs_estimator/plot/velocity/position" color="#1f77b4"/>
       <curve name="/rs_estimator/plot/velocity.lower/position" color="#aec7e8"/>
       <curve name="/rs_estimator/plot/velocity.upper/position" color="#aec7e8"/>
       <curve name="/kf_estimator/plot/velocity/position" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="NIS against its χ² bounds (99 %), windowed mean from /diagnostics">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0.000000" right="20.000000" top="1.000000" bottom="0.000000"/>
       <limitY/>
       <curve name="/rs_estimator/plot/nis/position" color="#1f77b4"/>
       <curve name="/kf_estimator/plot/nis/position" color="#ff7f0e"/>
       <curve name="/rs_estimator/plot/nis.lower/position" color="#7f7f7f"/>
       <curve name="/rs_estimator/plot/nis.upper/position" color="#7f7f7f"/>
       <curve name="/diagnostics//rs_estimator/rs_estimator: estimator/nis_window_mean" color="#17becf"/>
      </plot>
     </DockArea>
     <DockArea name="θ and mode (1 = rs, 0 = kf)">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0.000000" right="20.000000" top="1.000000" bottom="0.000000"/>
       <limitY/>
       <curve name="/rs_estimator/plot/theta/position" color="#1f77b4"/>
       <curve name="/rs_estimator/plot/mode/position" color="#9467bd"/>
       <curve name="/kf_estimator/plot/mode/position" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="Â (true A = [1, 0.01; 0, 0.995])">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0.000000" right="20.000000" top="1.000000" bottom="0.000000"/>
       <limitY/>
       <curve name="/rs_estimator/model/A[0,0]/position" color="#1f77b4"/>
       <curve name="/rs_estimator/model/A[0,1]/position" color="#ff7f0e"/>
       <curve name="/rs_estimator/model/A[1,0]/position" color="#2ca02c"/>
       <curve name="/rs_estimator/model/A[1,1]/position" color="#d62728"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <!-- - - - - - - - - - - - - - - -->
 <Plugins>
  <plugin ID="ROS2 Topic Subscriber">
   <use_header_stamp value="true"/>
   <discard_large_arrays value="true"/>
   <max_array_size value="100"/>
   <selected_topics>
    <topic name="/diagnostics"/>
    <topic name="/kf_estimator/plot"/>
    <topic name="/rs_estimator/model"/>
    <topic name="/rs_estimator/plot"/>
    <topic name="/target/ground_truth"/>
   </selected_topics>
  </plugin>
 </Plugins>
 <previouslyLoaded_Streamer name="ROS2 Topic Subscriber"/>
 <customMathEquations/>
 <snippets/>
</root>
