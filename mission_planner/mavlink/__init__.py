"""MAVLink link code: URLs to connections (``link``), the mission protocol over pymavlink
(``mission_transfer``) and over mavsdk 4.x (``mavsdk_transfer``)."""
