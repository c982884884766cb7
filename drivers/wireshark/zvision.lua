-- ZVISION ML-30S family LiDAR: a Wireshark dissector (Lua, Wireshark 3.6 or later).
--
-- One protocol, "zvision", for everything the device says on its three ports
-- (shared/specs/ml30s.md):
--   UDP data port (2368)       1304-byte point packets (§2), 1040-byte CAL angle-table packets
--                              when table broadcasting is on (§4.2), the 72-byte mark datagram
--                              and the receiver's 6-byte "re-con" wake-up (§7.2, §7.4)
--   UDP heartbeat port (55000) ZVSHEARTBEAT (ML30S A1/B1/B2, 138 bytes, §7.3), zvision (ML30S+ A1,
--                              512 bytes), ZVSML30S+ and ZVSMLXS (tag only)
--   TCP control port (3000)    commands BA xx yy zz (§7.5), their acknowledgements, the angle
--                              table as back-to-back 1040-byte CAL packets, and the ML30S+ B1
--                              framed exchange (checksummed reply and chunks, §4.2)
-- The ports are preferences (Edit > Preferences > Protocols > ZVISION).
--
-- Every point is decoded: its distance in metres, reflectivity and the raw 13 flag bits (the
-- return type is bits 9-8), and where it belongs, as drivers.ml30s places it: point index (packet order),
-- fire number, calibration row and field of view (§2.7, §3.1). Each point packet also gets the
-- number of the frame it belongs to in the capture (0 for the first, counted per sender on
-- each wrap of seq), the way drivers.ml30s numbers frames.

local zv = Proto("zvision", "ZVISION ML-30S LiDAR")

local RANGE_UNIT_M = 0.0015
local PACKET_LEN = 1304
local CAL_LEN = 1040
local ML30S_FOV = { [0] = 0, 6, 1, 7, 2, 4, 3, 5 }

local model_names = {
  [0x04] = "ML30S A1/B1", [0x08] = "ML30S (0x08)", [0x80] = "ML30S A1, downsampled",
  [0x09] = "ML30S 190-line", [0x0A] = "ML30S 190-line", [0x0B] = "ML30S+", [0x0C] = "ML30S+ (0x0C)",
  [0xFF] = "ML30-B1", [0x05] = "MLX(S)", [0x06] = "MLY-A", [0x07] = "MLY-B",
}
local flag_names = { [0xAAAA] = "frame start", [0xCCCC] = "continuation", [0xBBBB] = "0xBBBB" }
local echo_names = { [1] = "single return", [2] = "dual return" }
local sync_names = { [1] = "PTP", [2] = "GPS", [0xFF] = "PTP" }
local echo_mode_names = {
  [1] = "single, first", [2] = "single, strongest", [4] = "single, last",
  [3] = "dual, first + strongest", [5] = "dual, first + last", [6] = "dual, strongest + last",
}
local downsample_names = { [0] = "none", [1] = "1/2", [2] = "1/4" }
local command_names = {
  [0x02] = "read version", [0x03] = "set device IP", [0x04] = "set destination port",
  [0x05] = "set time sync", [0x06] = "set destination IP", [0x07] = "read calibration",
  [0x08] = "read serial number", [0x09] = "set subnet mask", [0x0A] = "set MAC",
  [0x0B] = "read configuration", [0x0C] = "reboot", [0x0D] = "ML30S+ read",
  [0x13] = "set echo mode", [0x16] = "calibration broadcast", [0x17] = "set downsample",
  [0x1D] = "DHCP switch", [0x1E] = "set gateway",
}
-- Commands with a value after BA <cmd> (§7.5): their total length.
local command_lengths = { [0x03] = 6, [0x04] = 6, [0x06] = 6, [0x09] = 6, [0x0A] = 8 }

local f = zv.fields
-- point packets
f.flag = ProtoField.uint16("zvision.flag", "Frame flag", base.HEX, flag_names)
f.echo = ProtoField.uint8("zvision.echo", "Echo count", base.DEC, echo_names, 0xC0)
f.ptp = ProtoField.bool("zvision.ptp", "PTP time format", 8, nil, 0x20)
f.seq = ProtoField.uint16("zvision.seq", "Packet seq", base.DEC, nil, 0x0FFF)
f.frame = ProtoField.uint32("zvision.frame", "Frame in capture", base.DEC)
f.type = ProtoField.uint8("zvision.type", "Type byte (model)", base.HEX, model_names)
f.mode = ProtoField.uint8("zvision.mode", "Mode byte (downsample code for type 0x80)", base.HEX)
f.layout = ProtoField.string("zvision.layout", "Layout")
f.time = ProtoField.relative_time("zvision.time", "Device time (since its clock's epoch)")
f.time_s = ProtoField.uint64("zvision.time.seconds", "Seconds", base.DEC)
f.time_ms = ProtoField.uint16("zvision.time.ms", "Milliseconds", base.DEC)
f.time_us = ProtoField.uint16("zvision.time.us", "Microseconds", base.DEC)
f.status = ProtoField.bytes("zvision.status", "Status words (undocumented)")
f.points = ProtoField.bytes("zvision.points", "Points")
f.point = ProtoField.uint32("zvision.point", "Point word", base.HEX)
f.p_index = ProtoField.uint32("zvision.point.index", "Point index (packet order)", base.DEC)
f.p_fire = ProtoField.uint32("zvision.point.fire", "Fire number", base.DEC)
f.p_distance = ProtoField.double("zvision.point.distance", "Distance, m")
f.p_flags = ProtoField.uint32("zvision.point.flags", "Flags (13 bits)", base.HEX, nil, 0x1FFF)
f.p_refl = ProtoField.uint32("zvision.point.reflectivity", "Reflectivity", base.DEC, nil, 0xFF)
f.p_fov = ProtoField.uint8("zvision.point.fov", "Field of view", base.DEC)
f.p_row = ProtoField.uint16("zvision.point.row", "Calibration row (0-based)", base.DEC)
-- CAL packets (UDP broadcast or on the TCP stream)
f.cal_code = ProtoField.string("zvision.cal.code", "Device code")
f.cal_seq = ProtoField.uint16("zvision.cal.seq", "CAL packet seq", base.DEC)
f.cal_mode = ProtoField.uint8("zvision.cal.mode", "Downsample mode", base.DEC, downsample_names)
f.cal_first_row = ProtoField.uint16("zvision.cal.first_row", "First calibration row", base.DEC)
f.cal_pair = ProtoField.bytes("zvision.cal.pair", "Angle pair")
f.cal_az = ProtoField.float("zvision.cal.azimuth", "Azimuth, deg")
f.cal_el = ProtoField.float("zvision.cal.elevation", "Elevation, deg")
-- heartbeats
f.hb_tag = ProtoField.string("zvision.hb.tag", "Heartbeat tag")
f.hb_version = ProtoField.uint16("zvision.hb.version", "Heartbeat version", base.HEX)
f.hb_serial = ProtoField.string("zvision.hb.serial", "Serial number")
f.hb_fpga = ProtoField.bytes("zvision.hb.fpga_version", "FPGA version")
f.hb_embedded = ProtoField.bytes("zvision.hb.embedded_version", "Embedded version")
f.hb_sysdiag = ProtoField.uint8("zvision.hb.system_diag", "System diagnostic status", base.HEX)
f.hb_hwdiag = ProtoField.uint32("zvision.hb.hardware_diag", "Hardware diagnostic status",
  base.HEX)
f.hb_ptp = ProtoField.uint8("zvision.hb.ptp_status", "PTP status", base.HEX)
f.hb_ip = ProtoField.ipv4("zvision.hb.ip", "Device IP")
f.hb_port = ProtoField.uint32("zvision.hb.data_port", "Data destination port", base.DEC)
f.hb_sync = ProtoField.uint8("zvision.hb.time_sync", "Time sync", base.DEC, sync_names)
f.hb_dest = ProtoField.ipv4("zvision.hb.dest_ip", "Destination IP")
f.hb_mask = ProtoField.ipv4("zvision.hb.netmask", "Subnet mask")
f.hb_echo = ProtoField.uint8("zvision.hb.echo_mode", "Echo mode", base.HEX, echo_mode_names)
f.hb_angle_send = ProtoField.uint8("zvision.hb.angle_send", "Auto-send angle table", base.DEC)
f.hb_downsample = ProtoField.uint8("zvision.hb.downsample", "Downsample mode", base.DEC,
  downsample_names)
f.hb_mac = ProtoField.ether("zvision.hb.mac", "MAC in use")
-- TCP control
f.cmd = ProtoField.uint8("zvision.cmd", "Command", base.HEX, command_names)
f.cmd_arg = ProtoField.bytes("zvision.cmd.arg", "Argument")
f.ack_cmd = ProtoField.uint8("zvision.ack.cmd", "Acknowledged command", base.HEX, command_names)
f.ack_status = ProtoField.uint16("zvision.ack.status", "Acknowledgement status", base.HEX,
  { [0] = "OK" })
f.b1_len = ProtoField.uint16("zvision.b1.length", "Length", base.DEC)
f.b1_status = ProtoField.uint8("zvision.b1.status", "Status", base.DEC, { [0] = "OK" })
f.b1_total = ProtoField.uint32("zvision.b1.total_bytes", "Calibration bytes", base.DEC)
f.b1_chunk = ProtoField.uint16("zvision.b1.chunk", "Chunk", base.DEC)
f.b1_mode = ProtoField.uint8("zvision.b1.mode", "Downsample mode", base.DEC, downsample_names)
f.b1_data_len = ProtoField.uint16("zvision.b1.data_length", "Data + checksum length", base.DEC)
f.checksum = ProtoField.uint16("zvision.checksum", "Checksum", base.HEX)
f.checksum_ok = ProtoField.bool("zvision.checksum.ok", "Checksum good")
f.mark = ProtoField.string("zvision.mark", "Recording mark")
f.text = ProtoField.string("zvision.text", "Text")

local e_malformed = ProtoExpert.new("zvision.malformed", "Not a valid ZVISION datagram",
  expert.group.MALFORMED, expert.severity.ERROR)
local e_flag = ProtoExpert.new("zvision.flag_seq", "Frame flag disagrees with seq",
  expert.group.PROTOCOL, expert.severity.WARN)
local e_model = ProtoExpert.new("zvision.unknown_model", "Unknown type byte or mode",
  expert.group.UNDECODED, expert.severity.WARN)
local e_checksum = ProtoExpert.new("zvision.bad_checksum", "Bad checksum",
  expert.group.CHECKSUM, expert.severity.ERROR)
local e_nack = ProtoExpert.new("zvision.nack", "Command refused by the device",
  expert.group.RESPONSE_CODE, expert.severity.NOTE)
zv.experts = { e_malformed, e_flag, e_model, e_checksum, e_nack }

zv.prefs.data_port = Pref.uint("Data port (UDP)", 2368, "Where the device sends point packets")
zv.prefs.heartbeat_port = Pref.uint("Heartbeat port (UDP)", 55000, "Device heartbeats")
zv.prefs.control_port = Pref.uint("Control port (TCP)", 3000, "Commands and the angle table")
zv.prefs.ep1 = Pref.bool("ML30S+ B1 EP1", false,
  "Point packets of type 0x0B/0x0C come from the 40 ms EP1 variant (packets cannot tell)")

-- ------------------------------------------------------------------------- layouts and slots

-- The layout a packet announces (ml30s.md §2.4): groups G, slots per group K, packets per
-- frame, and how slots map to fire, row and FOV. nil for an unknown type.
local layouts = {}
local function layout_of(type_byte, mode_byte, echo)
  local key = type_byte * 65536 + mode_byte * 4 + echo + (zv.prefs.ep1 and 2 ^ 30 or 0)
  local cached = layouts[key]
  if cached ~= nil then return cached or nil end
  local lay = nil
  if echo == 1 or echo == 2 then
    if type_byte == 0x04 or type_byte == 0x08 or type_byte == 0x80 or type_byte == 0x09
        or type_byte == 0x0A then
      local ds = 1
      if type_byte == 0x80 then ds = ({ [0] = 1, [1] = 2, [2] = 4 })[mode_byte] end
      if ds ~= nil then
        local lines = (type_byte == 0x09 or type_byte == 0x0A) and 190 or 160
        lay = { model = "ML30S", G = 40 / echo, K = 8 * echo, echo = echo, ds = ds,
                packets = lines * echo / ds }
      end
    elseif type_byte == 0x0B or type_byte == 0x0C then
      if zv.prefs.ep1 then
        lay = { model = "ML30S+ EP1", G = 40 / echo, K = 8 * echo, echo = echo, ds = 1,
                packets = 160 * echo }
      else
        lay = { model = "ML30S+", G = 80 / echo, K = 4 * echo, echo = echo, ds = 1,
                packets = 160 * echo }
      end
    end
  end
  if lay ~= nil then
    -- per slot of a packet (0..319): fire within the packet, FOV, and the row's group offset
    lay.fire, lay.fov, lay.group = {}, {}, {}
    local per_fire = lay.K / echo
    for s = 0, 319 do
      local g, k = math.floor(s / lay.K), s % lay.K
      local j
      if lay.model == "ML30S" and echo == 2 then
        j = 2 * math.floor(k / 4) + (k % 4) % 2 -- blocks of four: (2b,1st)(2b+1,1st)(2b,2nd)..
      else
        j = (lay.model == "ML30S") and k or math.floor(k / echo)
      end
      lay.fire[s] = g * per_fire + j
      lay.fov[s] = (lay.model == "ML30S") and ML30S_FOV[j] or j
      lay.group[s] = g
    end
    local ds_name = lay.ds > 1 and (", 1/" .. lay.ds) or ""
    lay.name = lay.model .. ds_name .. ", " .. echo_names[echo] .. ", " .. lay.packets
      .. " packets/frame"
  end
  layouts[key] = lay or false
  return lay
end

-- ----------------------------------------------------------------------------- frame numbers

-- Frame number of each point packet, decided on the first pass in capture order and kept by
-- packet number, so a second pass (or the GUI) shows the same.
local frame_of = {}
local last_of_sender = {}

function zv.init()
  frame_of = {}
  last_of_sender = {}
  layouts = {}
end

local function frame_number(pinfo, seq)
  local n = frame_of[pinfo.number]
  if n ~= nil then return n end
  local sender = tostring(pinfo.src) .. ":" .. tostring(pinfo.src_port)
  local last = last_of_sender[sender]
  if last == nil then
    n = 0
  elseif seq <= last.seq then
    n = last.frame + 1
  else
    n = last.frame
  end
  last_of_sender[sender] = { frame = n, seq = seq }
  frame_of[pinfo.number] = n
  return n
end

-- ----------------------------------------------------------------------------- point packets

-- The packet's device time as (seconds, nanoseconds): PTP seconds, or a GPS/UTC calendar date
-- (year since 2000, as the ROS driver reads it).
local function device_time(tvb, ptp)
  local ns = tvb(1290, 2):uint() * 1000000 + tvb(1292, 2):uint() * 1000
  if ptp then
    return tvb(1284, 2):uint() * 4294967296 + tvb(1286, 4):uint(), ns
  end
  local t = os.time({ year = 2000 + tvb(1284, 1):uint(), month = tvb(1285, 1):uint(),
    day = tvb(1286, 1):uint(), hour = tvb(1287, 1):uint(), min = tvb(1288, 1):uint(),
    sec = tvb(1289, 1):uint(), isdst = false })
  return t or 0, ns
end

local function dissect_points(tvb, tree, lay, seq)
  local pts = tree:add(f.points, tvb(4, 1280))
  pts:set_text(string.format("Points (%d groups of %d)", lay.G, lay.K))
  local rows_per_half = nil
  if lay.model == "ML30S+" then rows_per_half = lay.packets / 2 end
  local seq_rows = rows_per_half and (seq % rows_per_half) or seq
  local upper = (rows_per_half and seq >= rows_per_half) and 4 or 0
  local fires_per_packet = 320 / lay.echo
  for s = 0, 319 do
    local r = tvb(4 + 4 * s, 4)
    local word = r:uint()
    local raw = math.floor(word / 8192)
    local fov = lay.fov[s] + upper
    local row = seq_rows * lay.G + lay.group[s]
    -- Seven fields a point: each tree item costs a Lua-to-C call, 512,000 points a capture.
    local item = pts:add(f.point, r, word, string.format(
      "Point %d: %.4f m, reflectivity %d, flags 0x%04x, FOV %d, row %d", seq * 320 + s,
      raw * RANGE_UNIT_M, word % 256, word % 8192, fov, row))
    item:add(f.p_index, r, seq * 320 + s)
    item:add(f.p_fire, r, seq * fires_per_packet + lay.fire[s])
    item:add(f.p_distance, r, raw * RANGE_UNIT_M)
    item:add(f.p_refl, r)
    item:add(f.p_flags, r)
    item:add(f.p_fov, r, fov)
    item:add(f.p_row, r, row)
  end
end

local function dissect_point_packet(tvb, pinfo, tree)
  local flag = tvb(0, 2):uint()
  local b2 = tvb(2, 1):uint()
  local seq = (b2 % 16) * 256 + tvb(3, 1):uint()
  local echo = math.floor(b2 / 64)
  local ptp = math.floor(b2 / 32) % 2 == 1
  local type_byte, mode_byte = tvb(1303, 1):uint(), tvb(1302, 1):uint()
  tree:add(f.flag, tvb(0, 2))
  if flag ~= 0xAAAA and flag ~= 0xCCCC and flag ~= 0xBBBB then
    tree:add_proto_expert_info(e_malformed, string.format("unknown frame flag 0x%04x", flag))
    return
  end
  if (flag == 0xAAAA and seq ~= 0) or (flag == 0xCCCC and seq == 0) then
    tree:add_proto_expert_info(e_flag, string.format("flag 0x%04x on seq %d", flag, seq))
  end
  tree:add(f.echo, tvb(2, 1))
  tree:add(f.ptp, tvb(2, 1))
  tree:add(f.seq, tvb(2, 2))
  local frame = frame_number(pinfo, seq)
  tree:add(f.frame, tvb(2, 2), frame):set_generated()
  local secs, nsecs = device_time(tvb, ptp)
  local t = tree:add(f.time, tvb(1284, 10), NSTime.new(secs, nsecs))
  if ptp then
    t:add(f.time_s, tvb(1284, 6), UInt64(tvb(1286, 4):uint(), tvb(1284, 2):uint()))
  end
  t:add(f.time_ms, tvb(1290, 2))
  t:add(f.time_us, tvb(1292, 2))
  tree:add(f.status, tvb(1294, 8))
  tree:add(f.mode, tvb(1302, 1))
  tree:add(f.type, tvb(1303, 1))
  local lay = layout_of(type_byte, mode_byte, echo)
  pinfo.cols.info = string.format("Frame %d, seq %d", frame, seq)
  if lay == nil then
    tree:add_proto_expert_info(e_model, string.format("type 0x%02x, mode 0x%02x, echo %d",
      type_byte, mode_byte, echo))
    return
  end
  tree:add(f.layout, tvb(1302, 2), lay.name):set_generated()
  if seq >= lay.packets then
    tree:add_proto_expert_info(e_malformed, string.format("seq %d beyond the %d packets of %s",
      seq, lay.packets, lay.name))
    return
  end
  pinfo.cols.info = string.format("Frame %d, seq %d/%d, %s", frame, seq, lay.packets, lay.model)
  dissect_points(tvb, tree, lay, seq)
end

-- ------------------------------------------------------------------------------ CAL packets

local function dissect_cal_packet(tvb, tree)
  local sub = tree:add(zv, tvb(0, CAL_LEN), "Calibration packet")
  sub:add(f.cal_code, tvb(3, 6))
  local seq = tvb(9, 2):uint()
  sub:add(f.cal_seq, tvb(9, 2))
  sub:add(f.cal_mode, tvb(13, 1))
  sub:add(f.cal_first_row, tvb(9, 2), seq * 16):set_generated()
  for i = 0, 127 do
    local pair = 128 * seq + i
    local r = tvb(16 + 8 * i, 8)
    local item = sub:add(f.cal_pair, r)
    item:set_text(string.format("Row %d FOV %d: azimuth %.3f deg, elevation %.3f deg",
      math.floor(pair / 8), pair % 8, r(0, 4):float(), r(4, 4):float()))
    item:add(f.cal_az, r(0, 4))
    item:add(f.cal_el, r(4, 4))
  end
  return seq
end

-- ------------------------------------------------------------------------------ heartbeats

-- (field, offset, length) of the two documented heartbeat layouts (§7.3)
local ML30S_HEARTBEAT = {
  { f.hb_tag, 0, 12 }, { f.hb_version, 12, 2 }, { f.hb_serial, 14, 18 }, { f.hb_fpga, 32, 4 },
  { f.hb_embedded, 48, 4 }, { f.hb_sysdiag, 56, 1 }, { f.hb_hwdiag, 57, 4 },
  { f.hb_ptp, 61, 1 }, { f.hb_ip, 64, 4 }, { f.hb_port, 68, 4 }, { f.hb_sync, 72, 1 },
  { f.hb_dest, 73, 4 }, { f.hb_mask, 78, 4 }, { f.hb_echo, 92, 1 }, { f.hb_angle_send, 96, 1 },
  { f.hb_downsample, 97, 1 }, { f.hb_mac, 132, 6 },
}
local ML30S_PLUS_HEARTBEAT = {
  { f.hb_tag, 0, 7 }, { f.hb_serial, 25, 18 }, { f.hb_ip, 59, 4 }, { f.hb_port, 63, 4 },
}

local function add_layout(tree, tvb, layout)
  for _, e in ipairs(layout) do tree:add(e[1], tvb(e[2], e[3])) end
end

local function dissect_heartbeat(tvb, pinfo, tree)
  local n = tvb:len()
  local head = tvb(0, math.min(n, 12)):string()
  if head:sub(1, 12) == "ZVSHEARTBEAT" and n >= 138 then
    add_layout(tree, tvb, ML30S_HEARTBEAT)
    pinfo.cols.info = "Heartbeat ML30S, serial " .. tvb(14, 18):stringz()
  elseif head:sub(1, 7) == "zvision" and n >= 67 then
    add_layout(tree, tvb, ML30S_PLUS_HEARTBEAT)
    pinfo.cols.info = "Heartbeat ML30S+, serial " .. tvb(25, 18):stringz()
  elseif head:sub(1, 9) == "ZVSML30S+" and n >= 48 then
    tree:add(f.hb_tag, tvb(0, 9))
    pinfo.cols.info = "Heartbeat ML30S+ B1"
  elseif head:sub(1, 7) == "ZVSMLXS" and n >= 48 then
    tree:add(f.hb_tag, tvb(0, 7))
    pinfo.cols.info = "Heartbeat MLXS"
  else
    tree:add_proto_expert_info(e_malformed, string.format("%d bytes, no heartbeat tag", n))
    return false
  end
  return true
end

-- --------------------------------------------------------------------------------- UDP side

local function dissect_udp(tvb, pinfo, tree)
  local n = tvb:len()
  pinfo.cols.protocol = "ZVISION"
  local sub = tree:add(zv, tvb())
  if pinfo.dst_port == zv.prefs.heartbeat_port or pinfo.src_port == zv.prefs.heartbeat_port then
    sub:set_text("ZVISION heartbeat")
    dissect_heartbeat(tvb, pinfo, sub)
    return n
  end
  if n == PACKET_LEN then
    sub:set_text("ZVISION point packet")
    dissect_point_packet(tvb, pinfo, sub)
  elseif n == CAL_LEN and tvb(0, 3):string() == "CAL" then
    local seq = dissect_cal_packet(tvb, sub)
    pinfo.cols.info = string.format("Calibration packet %d (broadcast)", seq)
  elseif n == 72 and tvb(0, 22):string() == "zvision-lidar-mark-tag" then
    sub:add(f.mark, tvb(0, 22))
    pinfo.cols.info = "Recording mark"
  elseif n == 6 and tvb(0, 6):string() == "re-con" then
    sub:add(f.text, tvb(0, 6))
    pinfo.cols.info = "Receiver wake-up (re-con)"
  else
    sub:add_proto_expert_info(e_malformed, string.format("%d bytes on the data port", n))
  end
  return n
end

-- --------------------------------------------------------------------------------- TCP side

local function sum16(tvb, offset, len)
  local s = 0
  for i = offset, offset + len - 1 do s = s + tvb(i, 1):uint() end
  return s % 65536
end

local function add_checksum(tree, tvb, offset, covered_from, covered_len)
  local want = sum16(tvb, covered_from, covered_len)
  local got = tvb(offset, 2):uint()
  tree:add(f.checksum, tvb(offset, 2))
  tree:add(f.checksum_ok, tvb(offset, 2), got == want):set_generated()
  if got ~= want then
    tree:add_proto_expert_info(e_checksum, string.format("0x%04x, the bytes sum to 0x%04x",
      got, want))
  end
  return got == want
end

-- Length of the control-stream PDU at offset, or nil when more bytes are needed; 0 when the
-- bytes are not ours. From the host: BA <cmd> commands (4, 6 or 8 bytes) or the 9-byte ML30S+
-- B1 frame. From the device: 1040-byte CAL packets, 4-byte acknowledgements, and the B1 reply
-- (5 + L bytes, its checksum valid) or chunk (30-byte header + D).
local function pdu_length(tvb, offset, from_device)
  local left = tvb:len() - offset
  if left < 4 then return nil end
  if from_device and tvb(offset, 3):string() == "CAL" then return CAL_LEN end
  if tvb(offset, 1):uint() ~= 0xBA then return 0 end
  local cmd = tvb(offset + 1, 1):uint()
  if not from_device then
    if cmd == 0x00 and tvb(offset + 2, 2):uint() == 0x0100 then return 9 end
    return command_lengths[cmd] or 4
  end
  if cmd ~= 0x00 then return 4 end
  if left < 5 then return nil end
  local L = tvb(offset + 2, 2):uint()
  if L == 2 or L == 6 then
    if left < 5 + L then return nil end
    if sum16(tvb, offset, 5 + L - 2) == tvb(offset + 5 + L - 2, 2):uint() then return 5 + L end
  end
  if left < 30 then return nil end
  return 30 + tvb(offset + 28, 2):uint()
end

local function dissect_control_pdu(tvb, pinfo, tree, from_device)
  local n = tvb:len()
  local sub = tree:add(zv, tvb())
  if from_device and n == CAL_LEN then
    return string.format("CAL %d", dissect_cal_packet(tvb, sub))
  end
  local cmd = tvb(1, 1):uint()
  if not from_device then
    if n == 9 then
      sub:set_text("ZVISION ML30S+ B1 read-calibration frame")
      sub:add(f.cmd_arg, tvb(0, 7))
      add_checksum(sub, tvb, 7, 0, 7)
      return "B1 read calibration"
    end
    sub:set_text("ZVISION command")
    sub:add(f.cmd, tvb(1, 1))
    sub:add(f.cmd_arg, tvb(2, n - 2))
    return "Command " .. (command_names[cmd] or string.format("0x%02x", cmd))
  end
  if n == 4 then
    sub:set_text("ZVISION acknowledgement")
    sub:add(f.ack_cmd, tvb(1, 1))
    sub:add(f.ack_status, tvb(2, 2))
    if tvb(2, 2):uint() ~= 0 then
      sub:add_proto_expert_info(e_nack, string.format("status 0x%04x", tvb(2, 2):uint()))
      return "Refused"
    end
    return "Ack"
  end
  if n == 7 or n == 11 then
    sub:set_text("ZVISION ML30S+ B1 reply")
    sub:add(f.b1_len, tvb(2, 2))
    sub:add(f.b1_status, tvb(4, 1))
    if n == 11 then sub:add(f.b1_total, tvb(5, 4)) end
    add_checksum(sub, tvb, n - 2, 0, n - 2)
    if tvb(4, 1):uint() ~= 0 then
      sub:add_proto_expert_info(e_nack, string.format("status %d", tvb(4, 1):uint()))
    end
    return "B1 reply"
  end
  sub:set_text("ZVISION ML30S+ B1 calibration chunk")
  local chunk = tvb(2, 2):uint()
  sub:add(f.b1_chunk, tvb(2, 2))
  sub:add(f.b1_mode, tvb(25, 1))
  sub:add(f.b1_data_len, tvb(28, 2))
  local pairs = math.floor((n - 32) / 8)
  for i = 0, pairs - 1 do
    local r = tvb(30 + 8 * i, 8)
    local item = sub:add(f.cal_pair, r)
    item:set_text(string.format("Pair %d: azimuth %.3f deg, elevation %.3f deg", i,
      r(0, 4):float(), r(4, 4):float()))
    item:add(f.cal_az, r(0, 4))
    item:add(f.cal_el, r(4, 4))
  end
  add_checksum(sub, tvb, n - 2, 0, n - 2)
  return string.format("B1 chunk %d", chunk)
end

local info_frame = nil -- the packet whose Info column this dissector last wrote

local function dissect_tcp(tvb, pinfo, tree)
  local from_device = pinfo.src_port == zv.prefs.control_port
  local offset = 0
  local infos = {}
  while offset < tvb:len() do
    local len = pdu_length(tvb, offset, from_device)
    if len == nil or offset + (len or 0) > tvb:len() then
      pinfo.desegment_offset = offset
      pinfo.desegment_len = len and (offset + len - tvb:len()) or DESEGMENT_ONE_MORE_SEGMENT
      break
    end
    if len == 0 and offset == 0 then
      return 0 -- not ours (port 3000 is popular): let TCP offer it to other dissectors
    end
    if len == 0 then
      local sub = tree:add(zv, tvb(offset))
      sub:add_proto_expert_info(e_malformed, "not a ZVISION control message")
      offset = tvb:len()
      break
    end
    infos[#infos + 1] = dissect_control_pdu(tvb(offset, len):tvb(), pinfo, tree, from_device)
    offset = offset + len
  end
  if #infos > 0 then
    pinfo.cols.protocol = "ZVISION"
    local text = #infos <= 3 and table.concat(infos, ", ")
      or (infos[1] .. " … " .. infos[#infos] .. string.format(" (%d messages)", #infos))
    -- TCP calls this again for the rest of a segment after a reassembled PDU: keep both.
    if info_frame == pinfo.number then
      pinfo.cols.info:append(", " .. text)
    else
      pinfo.cols.info = text
    end
    info_frame = pinfo.number
  end
  -- Bytes kept for reassembly count as taken: returning fewer would tell TCP they are not ours.
  return tvb:len()
end

function zv.dissector(tvb, pinfo, tree)
  if pinfo.port_type == 2 then -- PT_TCP
    return dissect_tcp(tvb, pinfo, tree)
  end
  return dissect_udp(tvb, pinfo, tree)
end

-- ------------------------------------------------------------------------------ registration

local registered = {}
local function register_ports()
  local udp, tcp = DissectorTable.get("udp.port"), DissectorTable.get("tcp.port")
  for _, r in ipairs(registered) do r[1]:remove(r[2], zv) end
  registered = {
    { udp, zv.prefs.data_port }, { udp, zv.prefs.heartbeat_port }, { tcp, zv.prefs.control_port },
  }
  for _, r in ipairs(registered) do r[1]:add(r[2], zv) end
end

function zv.prefs_changed()
  layouts = {}
  register_ports()
end

register_ports()
