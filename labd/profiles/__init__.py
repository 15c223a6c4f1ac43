"""Typed, validated hardware profiles (``hardware_profiles/*.toml``); imports only labd.core."""

from labd.profiles._load import (
    REPOSITORY_PROFILES_DIR,
    available_profiles,
    load_profile,
    parse_profile,
    profile_dirs,
    resolve_profile,
)
from labd.profiles._schema import (
    ActuationProfile,
    BoardProfile,
    DisturbanceProfile,
    EmulatorProfile,
    LoopProfile,
    PlantProfile,
    Profile,
    RegulatorChannelProfile,
    RegulatorsProfile,
    SerialPortProfile,
    Tier,
    TrackerProfile,
)

__all__ = [
    "REPOSITORY_PROFILES_DIR",
    "ActuationProfile",
    "BoardProfile",
    "DisturbanceProfile",
    "EmulatorProfile",
    "LoopProfile",
    "PlantProfile",
    "Profile",
    "RegulatorChannelProfile",
    "RegulatorsProfile",
    "SerialPortProfile",
    "Tier",
    "TrackerProfile",
    "available_profiles",
    "load_profile",
    "parse_profile",
    "profile_dirs",
    "resolve_profile",
]
