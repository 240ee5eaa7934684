#!/usr/bin/env python3
"""Reference CFG-VALSET/VALGET/VALDEL bytes from pyubx2 (independent encoder), for tests/valset_vectors.rs.

Run: pip install pyubx2 && python3 gen_pyubx2_vectors.py > pyubx2_vectors.json
Configs are written here by u-blox key NAME (pyubx2's configdb resolves ids and types), so the Rust
side's hand-written key ids are checked too.
"""
import json
import pyubx2
from pyubx2 import UBXMessage
from pyubx2.ubxhelpers import cfgname2key

ROVER = [  # RoverConfig::default() on USB, RAM layer
    ("CFG_RATE_MEAS", 100), ("CFG_RATE_NAV", 1), ("CFG_USBOUTPROT_UBX", 1), ("CFG_USBOUTPROT_NMEA", 0),
    ("CFG_USBINPROT_RTCM3X", 1), ("CFG_MSGOUT_UBX_NAV_PVT_USB", 1), ("CFG_MSGOUT_UBX_NAV_HPPOSLLH_USB", 1),
    ("CFG_MSGOUT_UBX_NAV_COV_USB", 1), ("CFG_MSGOUT_UBX_NAV_STATUS_USB", 1), ("CFG_MSGOUT_UBX_NAV_RELPOSNED_USB", 1),
    ("CFG_MSGOUT_UBX_NAV_SAT_USB", 0), ("CFG_MSGOUT_UBX_RXM_RTCM_USB", 1), ("CFG_MSGOUT_UBX_MON_HW_USB", 10),
    ("CFG_MSGOUT_UBX_TIM_TP_USB", 10), ("CFG_MSGOUT_UBX_RXM_RAWX_USB", 0), ("CFG_MSGOUT_UBX_RXM_SFRBX_USB", 0),
    ("CFG_MSGOUT_UBX_NAV_EOE_USB", 1), ("CFG_NAVHPG_DGNSSMODE", 3),
]
BASE_SVIN = [  # BaseConfig survey-in 120 s, 2.5 cm, UART2, default RTCM set
    ("CFG_TMODE_MODE", 1), ("CFG_TMODE_SVIN_MIN_DUR", 120), ("CFG_TMODE_SVIN_ACC_LIMIT", 250),
    ("CFG_UART2OUTPROT_RTCM3X", 1), ("CFG_MSGOUT_RTCM_3X_TYPE1005_UART2", 1), ("CFG_MSGOUT_RTCM_3X_TYPE1074_UART2", 1),
    ("CFG_MSGOUT_RTCM_3X_TYPE1084_UART2", 1), ("CFG_MSGOUT_RTCM_3X_TYPE1094_UART2", 1),
    ("CFG_MSGOUT_RTCM_3X_TYPE1124_UART2", 1), ("CFG_MSGOUT_RTCM_3X_TYPE1230_UART2", 1),
]
BASE_FIXED = [  # ECEF of the F9T capture's 1005 (pyrtcm), acc 5 cm
    ("CFG_TMODE_MODE", 2), ("CFG_TMODE_POS_TYPE", 0),
    ("CFG_TMODE_ECEF_X", -238607273), ("CFG_TMODE_ECEF_X_HP", -10),
    ("CFG_TMODE_ECEF_Y", -392219250), ("CFG_TMODE_ECEF_Y_HP", -49),
    ("CFG_TMODE_ECEF_Z", 441436341), ("CFG_TMODE_ECEF_Z_HP", 31),
    ("CFG_TMODE_FIXED_POS_ACC", 500),
]

def hexs(msg):
    return msg.serialize().hex()

out = {"pyubx2_version": pyubx2.version if hasattr(pyubx2, "version") else "?", "single": [], "combined": {}}
for group, items, layers in (("rover", ROVER, 1), ("base_svin", BASE_SVIN, 1), ("base_fixed", BASE_FIXED, 7)):
    for name, value in items:
        key, _typ = cfgname2key(name)
        out["single"].append({"group": group, "name": name, "key": key, "value": value, "layers": layers,
                              "hex": hexs(UBXMessage.config_set(layers, 0, [(name, value)]))})
    out["combined"][group] = {"layers": layers, "hex": hexs(UBXMessage.config_set(layers, 0, items))}
out["valget_ram"] = hexs(UBXMessage.config_poll(0, 0, ["CFG_RATE_MEAS", "CFG_MSGOUT_UBX_NAV_PVT_USB", "CFG_NAVHPG_DGNSSMODE"]))
out["valdel_bbr_flash"] = hexs(UBXMessage.config_del(6, 0, ["CFG_RATE_MEAS", "CFG_NAVHPG_DGNSSMODE"]))
print(json.dumps(out, indent=1))
