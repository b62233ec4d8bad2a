<!--
  KUKA Ethernet RSI XML (RSI 1.1 on KR C2, KSS 5.4/5.5; same shape on RSI 2.x): the controller
  side of the link to the ibvs robot-adapter (`ibvs robot-adapter`, backend rsi-udp).
  Copy to C:\KRC\ROBOTER\INIT\ on the controller (KR C4 / RSI 3: C:\KRC\ROBOTER\Config\User\
  Common\SensorInterface\) and reference it by name from the KRL program (ibvs_sensor_guided.src).

  Every 12 ms IPO cycle the controller sends to IP_NUMBER:PORT
      <Rob Type="KUKA"><RIst .../><RSol .../><AIPos .../><ASPos .../><Delay D=".."/><IPOC>..</IPOC></Rob>
  and expects, within the cycle,
      <Sen Type="ImFree"><RKorr X=".." Y=".." Z=".." A=".." B=".." C=".."/><IPOC>(echoed)</IPOC></Sen>
  The adapter needs RIst, RSol, Delay and IPOC (AIPos/ASPos are read when present); it answers
  exactly the RKorr element below. Example addresses: the servo PC 192.168.1.2 (the adapter's
  rsi-listen option 192.168.1.2:49152), the controller 192.168.1.1 (its rsi-peer option).
-->
<ROOT>
  <CONFIG>
    <IP_NUMBER>192.168.1.2</IP_NUMBER>   <!-- the servo PC running the robot-adapter -->
    <PORT>49152</PORT>                   <!-- the adapter's rsi-listen port -->
    <SENTYPE>ImFree</SENTYPE>            <!-- the Type of the <Sen> answer -->
    <ONLYSEND>FALSE</ONLYSEND>           <!-- FALSE: an answer is expected every cycle -->
  </CONFIG>

  <!-- What the controller sends (INDX="INTERNAL": values the RSI object fills in itself). -->
  <SEND>
    <ELEMENTS>
      <ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" />   <!-- actual pose X..C -->
      <ELEMENT TAG="DEF_RSol" TYPE="DOUBLE" INDX="INTERNAL" />   <!-- commanded pose X..C -->
      <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL" />  <!-- actual axes A1..A6 -->
      <ELEMENT TAG="DEF_ASPos" TYPE="DOUBLE" INDX="INTERNAL" />  <!-- commanded axes A1..A6 -->
      <ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL" />    <!-- late answers counted -->
    </ELEMENTS>
  </SEND>

  <!-- What the controller reads from the answer: the relative correction, channels 1..6 of
       the ETHERNET object, wired to the ST_PATHCORR object in the KRL program.
       HOLDON="0": a late cycle resets the value to 0, i.e. applies no correction (the safe
       choice for relative corrections; HOLDON="1" would repeat the last one). -->
  <RECEIVE>
    <ELEMENTS>
      <ELEMENT TAG="RKorr.X" TYPE="DOUBLE" INDX="1" HOLDON="0" />
      <ELEMENT TAG="RKorr.Y" TYPE="DOUBLE" INDX="2" HOLDON="0" />
      <ELEMENT TAG="RKorr.Z" TYPE="DOUBLE" INDX="3" HOLDON="0" />
      <ELEMENT TAG="RKorr.A" TYPE="DOUBLE" INDX="4" HOLDON="0" />
      <ELEMENT TAG="RKorr.B" TYPE="DOUBLE" INDX="5" HOLDON="0" />
      <ELEMENT TAG="RKorr.C" TYPE="DOUBLE" INDX="6" HOLDON="0" />
    </ELEMENTS>
  </RECEIVE>
</ROOT>
